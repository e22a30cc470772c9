//! Scene input: bundled meshes, bad meshes, the three PLY encodings, gzip,
//! fan triangulation, triangle ids and dropped triangles.

mod common;

use common::data;
use mlbvh::{Error, Scene, TriangleSource};
use std::io::Write;

fn all_triangles(s: &Scene) -> Vec<(u32, [[f32; 3]; 3])> {
    let mut v = Vec::new();
    s.for_each_chunk(&mut |c| {
        v.extend(c.ids.iter().copied().zip(c.triangles.iter().map(|t| t.v)));
        Ok(())
    })
    .unwrap();
    v
}

#[test]
fn bundled_good_meshes_load_with_known_counts() {
    for (file, tris) in [
        ("good/bunny.obj", 69_666),
        ("good/dragon_vrip_res2.ply.gz", 202_520),
        ("good/dragon_vrip_res4.ply.gz", 11_102),
        // Textures are deliberately not bundled: a geometry load must not need them.
        ("good/clearcoat/ClearCoatTest.gltf", 37_116),
    ] {
        let s = Scene::load(data(file)).unwrap_or_else(|e| panic!("{file}: {e}"));
        assert_eq!(s.input_triangles(), tris, "{file}");
        assert_eq!(s.len_kept() + s.dropped().total(), tris, "{file}");
    }
}

#[test]
fn bad_meshes_give_clear_errors_or_drop_and_count() {
    for (file, expect) in [
        ("bad/IndexOutOfRange.gltf", "out of range"),
        ("bad/AllIndicesOutOfRange.gltf", "out of range"),
        ("bad/RecursiveNodes.gltf", "cycle"),
        ("bad/missingbin/BoxTextured.gltf", "BoxTextured0.bin"),
        ("bad/suzanne_draco.glb", "KHR_draco_mesh_compression"),
        ("bad/BoxWithInfinites.glb", "non-finite"),
    ] {
        let e = Scene::load(data(file)).expect_err(file).to_string();
        assert!(e.contains(expect), "{file}: {e}");
        assert!(!e.contains('\n'), "{file}: error is not one line: {e}");
    }
}

#[test]
fn unknown_format_and_missing_file() {
    assert!(matches!(Scene::load(data("good/nothing.obj")), Err(Error::Io { .. })));
    assert!(matches!(Scene::load(data("../common/mod.rs")), Err(Error::UnknownFormat { .. })));
}

/// A quad, a pentagon, a zero-area triangle and one with a NaN vertex,
/// with extra properties and an extra element to skip.
const VERTS: [[f32; 3]; 8] = [
    [0.0, 0.0, 0.0],
    [1.0, 0.0, 0.0],
    [1.0, 1.0, 0.0],
    [0.0, 1.0, 0.0],
    [2.0, 0.0, 1.0],
    [3.0, 0.5, 1.0],
    [4.0, 0.0, 1.0],
    [f32::NAN, 0.0, 0.0],
];
const FACES: [&[u32]; 4] = [&[0, 1, 2, 3], &[4, 5, 6, 2, 1], &[0, 1, 1], &[7, 1, 2]];

fn ply(format: &str) -> Vec<u8> {
    let mut out = Vec::new();
    writeln!(out, "ply\nformat {format} 1.0\ncomment made by a test\nelement vertex {}", VERTS.len()).unwrap();
    writeln!(out, "property float x\nproperty uchar red\nproperty float y\nproperty float z\nproperty double extra").unwrap();
    writeln!(out, "element face {}\nproperty uchar flags\nproperty list uchar int vertex_indices\nproperty list ushort float texcoord", FACES.len()).unwrap();
    writeln!(out, "element edge 1\nproperty int vertex1\nproperty int vertex2\nend_header").unwrap();
    let be = format == "binary_big_endian";
    macro_rules! put {
        ($v:expr) => {
            if be { out.extend_from_slice(&$v.to_be_bytes()) } else { out.extend_from_slice(&$v.to_le_bytes()) }
        };
    }
    for v in VERTS {
        if format == "ascii" {
            writeln!(out, "{} 7 {} {} 0.25", v[0], v[1], v[2]).unwrap();
        } else {
            put!(v[0]);
            put!(7u8);
            put!(v[1]);
            put!(v[2]);
            put!(0.25f64);
        }
    }
    for f in FACES {
        if format == "ascii" {
            let idx: Vec<String> = f.iter().map(|i| i.to_string()).collect();
            writeln!(out, "3 {} {} 2 0.5 0.5", f.len(), idx.join(" ")).unwrap();
        } else {
            put!(3u8);
            put!(f.len() as u8);
            for &i in f {
                put!(i as i32);
            }
            put!(2u16);
            put!(0.5f32);
            put!(0.5f32);
        }
    }
    if format == "ascii" {
        writeln!(out, "0 1").unwrap();
    } else {
        put!(0i32);
        put!(1i32);
    }
    out
}

fn gz(bytes: &[u8]) -> Vec<u8> {
    let mut e = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::fast());
    e.write_all(bytes).unwrap();
    e.finish().unwrap()
}

fn load_bytes(name: &str, bytes: &[u8]) -> mlbvh::Result<Scene> {
    let dir = std::env::temp_dir().join(format!("mlbvh-test-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let p = dir.join(name);
    std::fs::write(&p, bytes).unwrap();
    let r = Scene::load(&p);
    std::fs::remove_dir_all(&dir).ok();
    r
}

#[test]
fn ply_encodings_agree_and_ids_count_dropped_triangles() {
    let reference = load_bytes("a.ply", &ply("ascii")).unwrap();
    // Fans: quad -> 2, pentagon -> 3, then one degenerate and one NaN.
    assert_eq!(reference.input_triangles(), 7);
    assert_eq!(reference.dropped().degenerate, 1);
    assert_eq!(reference.dropped().non_finite, 1);
    let tris = all_triangles(&reference);
    assert_eq!(tris.iter().map(|t| t.0).collect::<Vec<_>>(), vec![0, 1, 2, 3, 4]);
    // Fan (0,k,k+1) of the pentagon 4 5 6 2 1.
    assert_eq!(tris[3].1, [VERTS[4], VERTS[6], VERTS[2]]);
    for (name, fmt) in [("le.ply", "binary_little_endian"), ("be.ply", "binary_big_endian")] {
        let s = load_bytes(name, &ply(fmt)).unwrap();
        assert_eq!(all_triangles(&s), tris, "{fmt}");
        assert_eq!(s.dropped(), reference.dropped(), "{fmt}");
    }
    let s = load_bytes("le.ply.gz", &gz(&ply("binary_little_endian"))).unwrap();
    assert_eq!(all_triangles(&s), tris);
}

#[test]
fn broken_ply_is_an_error_not_a_panic() {
    let good = ply("binary_little_endian");
    // Every truncation either loads fewer faces with an error or fails cleanly.
    for cut in (0..good.len()).step_by(7) {
        if let Err(e) = load_bytes("t.ply", &good[..cut]) {
            assert!(!e.to_string().contains('\n'));
        }
    }
    let mut bad_index = ply("ascii");
    let text = String::from_utf8(bad_index.clone()).unwrap().replace("3 4 0 1 2 3", "3 4 0 1 2 99");
    bad_index = text.into_bytes();
    let e = load_bytes("i.ply", &bad_index).unwrap_err().to_string();
    assert!(e.contains("out of range"), "{e}");
    let e = load_bytes("h.ply", b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\n").unwrap_err();
    assert!(e.to_string().contains("end_header"), "{e}");
}

#[test]
fn obj_polygons_fan_and_gzip_is_transparent() {
    let obj = "o a\nv 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf 1 2 3 4\no b\nv 5 5 5\nv 6 5 5\nv 6 6 5\nf 5 6 7\nf 5 5 6\n";
    let s = load_bytes("m.obj", obj.as_bytes()).unwrap();
    assert_eq!(s.input_triangles(), 4);
    assert_eq!(s.dropped().degenerate, 1);
    let t = all_triangles(&s);
    assert_eq!(t[1].1, [[0.0, 0.0, 0.0], [1.0, 1.0, 0.0], [0.0, 1.0, 0.0]]);
    assert_eq!(t[2].0, 2);
    let z = load_bytes("m.obj.gz", &gz(obj.as_bytes())).unwrap();
    assert_eq!(all_triangles(&z), t);
    assert!(load_bytes("bad.obj", b"v 0 0 0\nf 1 2 3\n").is_err());
}

#[test]
fn gltf_nodes_in_order_with_transforms() {
    // One triangle mesh, instanced by root 0 (translated +10 x, with child
    // 1 translated +1 y) and root 2 (scaled by 2); ids follow depth-first order.
    let tri: Vec<u8> = [0f32, 0., 0., 1., 0., 0., 0., 1., 0.].iter().flat_map(|f| f.to_le_bytes()).collect();
    let b64 = base64(&tri);
    let json = format!(
        r#"{{"asset":{{"version":"2.0"}},"scene":0,"scenes":[{{"nodes":[0,2]}}],
        "nodes":[{{"mesh":0,"translation":[10,0,0],"children":[1]}},{{"mesh":0,"translation":[0,1,0]}},{{"mesh":0,"scale":[2,2,2]}}],
        "meshes":[{{"primitives":[{{"attributes":{{"POSITION":0}}}}]}}],
        "accessors":[{{"bufferView":0,"componentType":5126,"count":3,"type":"VEC3","min":[0,0,0],"max":[1,1,0]}}],
        "bufferViews":[{{"buffer":0,"byteLength":36}}],
        "buffers":[{{"byteLength":36,"uri":"data:application/octet-stream;base64,{b64}"}}]}}"#
    );
    let s = load_bytes("n.gltf", json.as_bytes()).unwrap();
    let t = all_triangles(&s);
    assert_eq!(t.len(), 3);
    assert_eq!(t[0].1[1], [11.0, 0.0, 0.0]);
    assert_eq!(t[1].1[2], [10.0, 2.0, 0.0]);
    assert_eq!(t[2].1[1], [2.0, 0.0, 0.0]);
}

fn base64(b: &[u8]) -> String {
    const A: &[u8; 64] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
    let mut s = String::new();
    for c in b.chunks(3) {
        let n = (c[0] as u32) << 16 | (*c.get(1).unwrap_or(&0) as u32) << 8 | *c.get(2).unwrap_or(&0) as u32;
        for k in 0..4 {
            if k <= c.len() {
                s.push(A[(n >> (18 - 6 * k) & 63) as usize] as char);
            } else {
                s.push('=');
            }
        }
    }
    s
}

#[test]
fn gltf_with_dangling_references_is_an_error_not_a_panic() {
    for (json, what) in [
        (r#"{"asset":{"version":"2.0"},"scenes":[{"nodes":[0]}],"nodes":[{"mesh":3}],"meshes":[{"primitives":[{"attributes":{"POSITION":9}}]}]}"#, "node 0 mesh"),
        (r#"{"asset":{"version":"2.0"},"scenes":[{"nodes":[0]}],"nodes":[{"mesh":0}],"meshes":[{"primitives":[{"attributes":{"POSITION":9}}]}]}"#, "accessor"),
        (r#"{"asset":{"version":"2.0"},"scenes":[{"nodes":[4]}]}"#, "scene 0"),
        (r#"{"asset":{"version":"2.0"},"scenes":[{"nodes":[0]}],"nodes":[{"mesh":0}],"meshes":[{"primitives":[{"attributes":{"POSITION":0}}]}],
            "accessors":[{"bufferView":0,"componentType":5126,"count":300,"type":"VEC3"}],"bufferViews":[{"buffer":0,"byteLength":36}],
            "buffers":[{"byteLength":36,"uri":"data:application/octet-stream;base64,AAAAAAAAAAAAAAAAAACAPwAAAAAAAAAAAAAAAAAAgD8AAAAA"}]}"#, "runs past"),
    ] {
        let e = load_bytes("d.gltf", json.as_bytes()).unwrap_err().to_string();
        assert!(e.contains(what), "{e}");
    }
    // A required extension that does not touch geometry is fine.
    let json = r#"{"asset":{"version":"2.0"},"extensionsUsed":["KHR_materials_clearcoat"],"extensionsRequired":["KHR_materials_clearcoat"],
        "scenes":[{"nodes":[]}]}"#;
    let s = load_bytes("c.gltf", json.as_bytes());
    assert!(matches!(s, Err(mlbvh::Error::EmptyScene { .. })), "{s:?}");
}
