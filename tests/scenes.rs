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
    writeln!(out, "ply\nformat {format} 1.0\ncomment made by a test\nelement vertex {}", VERTS.len())
        .unwrap();
    writeln!(
        out,
        "property float x\nproperty uchar red\nproperty float y\nproperty float z\nproperty double extra"
    )
    .unwrap();
    writeln!(out, "element face {}\nproperty uchar flags\nproperty list uchar int vertex_indices\nproperty list ushort float texcoord", FACES.len()).unwrap();
    writeln!(out, "element edge 1\nproperty int vertex1\nproperty int vertex2\nend_header").unwrap();
    let be = format == "binary_big_endian";
    macro_rules! put {
        ($v:expr) => {
            if be {
                out.extend_from_slice(&$v.to_be_bytes())
            } else {
                out.extend_from_slice(&$v.to_le_bytes())
            }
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
        (
            r#"{"asset":{"version":"2.0"},"scenes":[{"nodes":[0]}],"nodes":[{"mesh":3}],"meshes":[{"primitives":[{"attributes":{"POSITION":9}}]}]}"#,
            "node 0 mesh",
        ),
        (
            r#"{"asset":{"version":"2.0"},"scenes":[{"nodes":[0]}],"nodes":[{"mesh":0}],"meshes":[{"primitives":[{"attributes":{"POSITION":9}}]}]}"#,
            "accessor",
        ),
        (r#"{"asset":{"version":"2.0"},"scenes":[{"nodes":[4]}]}"#, "scene 0"),
        (
            r#"{"asset":{"version":"2.0"},"scenes":[{"nodes":[0]}],"nodes":[{"mesh":0}],"meshes":[{"primitives":[{"attributes":{"POSITION":0}}]}],
            "accessors":[{"bufferView":0,"componentType":5126,"count":300,"type":"VEC3"}],"bufferViews":[{"buffer":0,"byteLength":36}],
            "buffers":[{"byteLength":36,"uri":"data:application/octet-stream;base64,AAAAAAAAAAAAAAAAAACAPwAAAAAAAAAAAAAAAAAAgD8AAAAA"}]}"#,
            "runs past",
        ),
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

// ---------------------------------------------------------------------------
// Hostile input: every loader must answer with an error (or a counted
// drop), never a panic, an abort, a hang or memory out of proportion to
// the file.

use mlbvh::scene::LoadOptions;
use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::path::PathBuf;

/// Counts this thread's heap bytes, so a test can bound what one load
/// takes; an allocation past the thread's limit fails (and aborts the
/// test binary) instead of swapping the machine to death.
struct Tracking;

thread_local! {
    static HEAP: Cell<i64> = const { Cell::new(0) };
    static PEAK: Cell<i64> = const { Cell::new(0) };
    static LIMIT: Cell<i64> = const { Cell::new(i64::MAX) };
}

impl Tracking {
    fn charge(n: usize) -> bool {
        HEAP.try_with(|h| {
            let now = h.get() + n as i64;
            if now > LIMIT.with(|l| l.get()) {
                return false;
            }
            h.set(now);
            PEAK.with(|p| p.set(p.get().max(now)));
            true
        })
        .unwrap_or(true)
    }
    fn credit(n: usize) {
        let _ = HEAP.try_with(|h| h.set(h.get() - n as i64));
    }
}

unsafe impl GlobalAlloc for Tracking {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        if !Self::charge(l.size()) {
            return std::ptr::null_mut();
        }
        unsafe { System.alloc(l) }
    }
    unsafe fn alloc_zeroed(&self, l: Layout) -> *mut u8 {
        if !Self::charge(l.size()) {
            return std::ptr::null_mut();
        }
        unsafe { System.alloc_zeroed(l) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        Self::credit(l.size());
        unsafe { System.dealloc(p, l) }
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, new: usize) -> *mut u8 {
        if new > l.size() && !Self::charge(new - l.size()) {
            return std::ptr::null_mut();
        }
        let q = unsafe { System.realloc(p, l, new) };
        if new < l.size() {
            Self::credit(l.size() - new);
        } else if q.is_null() {
            Self::credit(new - l.size());
        }
        q
    }
}

#[global_allocator]
static ALLOC: Tracking = Tracking;

/// Runs `f` with at most `limit` more heap bytes on this thread; returns
/// its result and the most it held at once.
fn bounded<T>(limit: u64, f: impl FnOnce() -> T) -> (T, u64) {
    let start = HEAP.with(|h| h.get());
    PEAK.with(|p| p.set(start));
    LIMIT.with(|l| l.set(start + limit as i64));
    let r = f();
    LIMIT.with(|l| l.set(i64::MAX));
    (r, (PEAK.with(|p| p.get()) - start).max(0) as u64)
}

const MIB: u64 = 1 << 20;

/// A temporary folder, removed when dropped.
struct Dir(PathBuf);

impl Dir {
    fn new(name: &str) -> Dir {
        let d = std::env::temp_dir().join(format!("mlbvh-hostile-{}-{name}", std::process::id()));
        std::fs::remove_dir_all(&d).ok();
        std::fs::create_dir_all(&d).unwrap();
        Dir(d)
    }
    fn write(&self, name: &str, bytes: &[u8]) -> PathBuf {
        let p = self.0.join(name);
        std::fs::create_dir_all(p.parent().unwrap()).unwrap();
        std::fs::write(&p, bytes).unwrap();
        p
    }
}

impl Drop for Dir {
    fn drop(&mut self) {
        std::fs::remove_dir_all(&self.0).ok();
    }
}

fn f32_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|f| f.to_le_bytes()).collect()
}

const TRI: [f32; 9] = [0., 0., 0., 1., 0., 0., 0., 1., 0.];

fn data_uri(b: &[u8]) -> String {
    format!("data:application/octet-stream;base64,{}", base64(b))
}

/// A glTF of one mesh (one primitive: POSITION accessor 0, optional
/// `indices`) with the given nodes, roots, accessors, views and buffers.
fn gltf_doc(
    nodes: &str,
    roots: &str,
    primitive_extra: &str,
    accessors: &str,
    views: &str,
    buffers: &str,
) -> String {
    format!(
        r#"{{"asset":{{"version":"2.0"}},"scene":0,"scenes":[{{"nodes":[{roots}]}}],"nodes":[{nodes}],
        "meshes":[{{"primitives":[{{"attributes":{{"POSITION":0}}{primitive_extra}}}]}}],
        "accessors":[{accessors}],"bufferViews":[{views}],"buffers":[{buffers}]}}"#
    )
}

/// One triangle, read from a buffer with this `uri`.
fn one_triangle_gltf(uri: &str) -> String {
    let uri = uri.replace('\\', "\\\\");
    gltf_doc(
        r#"{"mesh":0}"#,
        "0",
        "",
        r#"{"bufferView":0,"componentType":5126,"count":3,"type":"VEC3"}"#,
        r#"{"buffer":0,"byteLength":36}"#,
        &format!(r#"{{"byteLength":36,"uri":"{uri}"}}"#),
    )
}

#[test]
fn gltf_buffer_uris_resolve_inside_the_scene_folder_only() {
    let d = Dir::new("uris");
    let secret = [5f32, 5., 5., 6., 5., 5., 5., 6., 5.];
    let secret_path = d.write("secret.bin", &f32_bytes(&secret));
    d.write("scene/inside.bin", &f32_bytes(&TRI));
    d.write("scene/in side.bin", &f32_bytes(&TRI));
    d.write("scene/sub/deeper.bin", &f32_bytes(&TRI));
    let abs = secret_path.display().to_string();
    let mut refused = vec![
        "../secret.bin".to_string(),
        "%2e%2e%2fsecret.bin".into(),
        "%2E%2E/secret.bin".into(),
        "..%5csecret.bin".into(),
        "..\\secret.bin".into(),
        "sub/../../secret.bin".into(),
        "sub/%2e%2e/%2e%2e/secret.bin".into(),
        abs.clone(),
        format!("file://{abs}"),
        format!("file:{abs}"),
        "file:../secret.bin".into(),
        "http://example.com/secret.bin".into(),
    ];
    #[cfg(unix)]
    {
        std::os::unix::fs::symlink(&secret_path, d.0.join("scene/link.bin")).unwrap();
        std::os::unix::fs::symlink(&d.0, d.0.join("scene/up")).unwrap();
        refused.push("link.bin".into());
        refused.push("up/secret.bin".into());
    }
    for (k, uri) in refused.iter().enumerate() {
        let p = d.write(&format!("scene/r{k}.gltf"), one_triangle_gltf(uri).as_bytes());
        match Scene::load(&p) {
            Ok(s) => panic!("uri {uri:?} was followed: {:?}", all_triangles(&s)),
            Err(e) => {
                let e = e.to_string();
                assert!(
                    e.contains("buffer 0") && e.contains("inside the scene's folder"),
                    "uri {uri:?}: {e}"
                );
            }
        }
    }
    for uri in [
        "inside.bin",
        "./inside.bin",
        "sub/../inside.bin",
        "sub/deeper.bin",
        "in%20side.bin",
        &data_uri(&f32_bytes(&TRI)),
    ] {
        let p = d.write("scene/ok.gltf", one_triangle_gltf(uri).as_bytes());
        let s = Scene::load(&p).unwrap_or_else(|e| panic!("uri {uri:?}: {e}"));
        assert_eq!(all_triangles(&s)[0].1[1], [1.0, 0.0, 0.0], "{uri}");
    }
    // A missing file is named, and a folder is not a buffer.
    let p = d.write("scene/m.gltf", one_triangle_gltf("nothing.bin").as_bytes());
    let e = Scene::load(&p).unwrap_err().to_string();
    assert!(e.contains("buffer 0") && e.contains("nothing.bin"), "{e}");
    let p = d.write("scene/m.gltf", one_triangle_gltf("sub").as_bytes());
    assert!(Scene::load(&p).is_err());
}

/// A glTF whose POSITION accessor (3 vertices) reads through a view with
/// `view_extra` fields, from 256 bytes of vertex data.
fn strided_gltf(
    accessor_extra: &str,
    view_extra: &str,
    primitive_extra: &str,
    more_accessors: &str,
) -> String {
    let mut data = f32_bytes(&TRI);
    data.resize(256, 0);
    gltf_doc(
        r#"{"mesh":0}"#,
        "0",
        primitive_extra,
        &format!(
            r#"{{"bufferView":0,"componentType":5126,"count":3,"type":"VEC3"{accessor_extra}}}{more_accessors}"#
        ),
        &format!(
            r#"{{"buffer":0,"byteLength":256{view_extra}}},{{"buffer":0,"byteOffset":0,"byteLength":256}}"#
        ),
        &format!(r#"{{"byteLength":256,"uri":"{}"}}"#, data_uri(&data)),
    )
}

#[test]
fn gltf_bad_strides_and_sparse_accessors_are_errors_not_panics() {
    // Sanity: tightly packed and an explicit stride of 12 load.
    for view in ["", r#","byteStride":12"#] {
        let s = load_bytes("s.gltf", strided_gltf("", view, "", "").as_bytes()).unwrap();
        assert_eq!(all_triangles(&s)[0].1, [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]);
    }
    for (acc, view, prim, more, what) in [
        ("", r#","byteStride":4"#, "", "", "byteStride"),
        ("", r#","byteStride":0"#, "", "", "byteStride"),
        ("", r#","byteStride":13"#, "", "", "byteStride"),
        ("", r#","byteStride":256"#, "", "", "byteStride"),
        // u16 indices through a view with a stride of 1 (the second view
        // gets the stride here).
        (
            "",
            "",
            r#","indices":1"#,
            r#",{"bufferView":2,"componentType":5123,"count":3,"type":"SCALAR"}"#,
            "byteStride",
        ),
        // No bufferView: all zeros by the spec; refused.
        ("NOVIEW", "", "", "", "bufferView"),
        // Sparse: count 0, an index past the count, indices not increasing,
        // a view too short, a strided sparse view.
        (
            r#","sparse":{"count":0,"indices":{"bufferView":1,"componentType":5121},"values":{"bufferView":1}}"#,
            "",
            "",
            "",
            "sparse",
        ),
        (
            r#","sparse":{"count":1,"indices":{"bufferView":1,"byteOffset":200,"componentType":5121},"values":{"bufferView":1}}"#,
            "",
            "",
            "",
            "sparse",
        ),
        (
            r#","sparse":{"count":2,"indices":{"bufferView":1,"byteOffset":40,"componentType":5121},"values":{"bufferView":1}}"#,
            "",
            "",
            "",
            "sparse",
        ),
        (
            r#","sparse":{"count":1,"indices":{"bufferView":1,"byteOffset":255,"componentType":5125},"values":{"bufferView":1}}"#,
            "",
            "",
            "",
            "sparse",
        ),
        (
            r#","sparse":{"count":1,"indices":{"bufferView":0,"componentType":5121},"values":{"bufferView":1}}"#,
            r#","byteStride":12"#,
            "",
            "",
            "sparse",
        ),
    ] {
        let mut json = strided_gltf(if acc == "NOVIEW" { "" } else { acc }, view, prim, more);
        if acc == "NOVIEW" {
            json = json.replacen(r#""bufferView":0,"componentType":5126"#, r#""componentType":5126"#, 1);
        }
        if prim.contains("indices") {
            json = json.replace(
                r#"{"buffer":0,"byteOffset":0,"byteLength":256}"#,
                r#"{"buffer":0,"byteOffset":0,"byteLength":256},{"buffer":0,"byteLength":16,"byteStride":1}"#,
            );
        }
        if acc.contains(r#""byteOffset":200"#) {
            // Sparse index 200: past the 3 vertices.
            json = json.replace(
                &data_uri(&{
                    let mut d = f32_bytes(&TRI);
                    d.resize(256, 0);
                    d
                }),
                &data_uri(&{
                    let mut d = f32_bytes(&TRI);
                    d.resize(256, 0);
                    d[200] = 200;
                    d
                }),
            );
        }
        if acc.contains(r#""byteOffset":40"#) {
            // Sparse indices 2 then 1: not increasing.
            json = json.replace(
                &data_uri(&{
                    let mut d = f32_bytes(&TRI);
                    d.resize(256, 0);
                    d
                }),
                &data_uri(&{
                    let mut d = f32_bytes(&TRI);
                    d.resize(256, 0);
                    d[40] = 2;
                    d[41] = 1;
                    d
                }),
            );
        }
        let r = std::panic::catch_unwind(|| load_bytes("s.gltf", json.as_bytes()));
        let e = match r {
            Err(_) => panic!("panicked on {acc} {view} {prim}"),
            Ok(Ok(_)) => panic!("loaded {acc} {view} {prim}"),
            Ok(Err(e)) => e.to_string(),
        };
        assert!(e.contains(what) && e.contains("accessor"), "{acc} {view} {prim}: {e}");
    }
    // A sound sparse accessor replaces vertex 2 with the 12 bytes at 36.
    let mut data = f32_bytes(&TRI);
    data.extend(f32_bytes(&[0.0, 2.0, 0.0]));
    data.push(2);
    data.resize(256, 0);
    let json = strided_gltf(
        r#","sparse":{"count":1,"indices":{"bufferView":1,"byteOffset":48,"componentType":5121},"values":{"bufferView":1,"byteOffset":36}}"#,
        "",
        "",
        "",
    )
    .replace(&data_uri(&{ let mut d = f32_bytes(&TRI); d.resize(256, 0); d }), &data_uri(&data));
    let s = load_bytes("s.gltf", json.as_bytes()).unwrap();
    assert_eq!(all_triangles(&s)[0].1[2], [0.0, 2.0, 0.0]);
}

#[test]
fn deep_gltf_node_chains_and_json_nesting_do_not_overflow_the_stack() {
    // 100k nodes, each the child of the one before; the last has the mesh
    // and every node moves it by +1 x.
    let n = 100_000;
    let mut nodes: Vec<String> =
        (0..n - 1).map(|k| format!(r#"{{"translation":[1,0,0],"children":[{}]}}"#, k + 1)).collect();
    nodes.push(r#"{"mesh":0,"translation":[1,0,0]}"#.into());
    let json = gltf_doc(
        &nodes.join(","),
        "0",
        "",
        r#"{"bufferView":0,"componentType":5126,"count":3,"type":"VEC3"}"#,
        r#"{"buffer":0,"byteLength":36}"#,
        &format!(r#"{{"byteLength":36,"uri":"{}"}}"#, data_uri(&f32_bytes(&TRI))),
    );
    let s = load_bytes("deep.gltf", json.as_bytes()).unwrap();
    assert_eq!(all_triangles(&s)[0].1[0], [n as f32, 0.0, 0.0]);
    // The same chain closed into a cycle is an error.
    let cyclic = json.replace(r#"{"mesh":0,"translation":[1,0,0]}"#, r#"{"mesh":0,"children":[0]}"#);
    let e = load_bytes("cycle.gltf", cyclic.as_bytes()).unwrap_err().to_string();
    assert!(e.contains("cycle"), "{e}");
    // JSON nested 100k deep, in extras, an unknown field and accessor min.
    let deep = format!("{}1{}", "[".repeat(n), "]".repeat(n));
    for json in [
        format!(r#"{{"asset":{{"version":"2.0"}},"extras":{deep}}}"#),
        format!(r#"{{"asset":{{"version":"2.0"}},"unknown":{deep}}}"#),
        format!(
            r#"{{"asset":{{"version":"2.0"}},"accessors":[{{"componentType":5126,"count":1,"type":"VEC3","min":{deep}}}]}}"#
        ),
    ] {
        // An error either way (there is no scene); what matters is that
        // the process is still here.
        let e = load_bytes("nest.gltf", json.as_bytes()).unwrap_err().to_string();
        assert!(!e.contains('\n'), "{e}");
    }
}

/// Nodes 0..levels each with children [k+1, k+1]: 2^levels paths to the
/// last node, which has `last`.
fn doubling_nodes(levels: usize, last: &str) -> String {
    let mut nodes: Vec<String> =
        (0..levels).map(|k| format!(r#"{{"children":[{},{}]}}"#, k + 1, k + 1)).collect();
    nodes.push(last.into());
    nodes.join(",")
}

fn one_mesh_gltf(nodes: &str, roots: &str) -> String {
    gltf_doc(
        nodes,
        roots,
        "",
        r#"{"bufferView":0,"componentType":5126,"count":3,"type":"VEC3"}"#,
        r#"{"buffer":0,"byteLength":36}"#,
        &format!(r#"{{"byteLength":36,"uri":"{}"}}"#, data_uri(&f32_bytes(&TRI))),
    )
}

#[test]
fn gltf_instancing_is_counted_and_refused_up_front() {
    // 2^40 instances of one triangle from a 1 KB file.
    let json = one_mesh_gltf(&doubling_nodes(40, r#"{"mesh":0}"#), "0");
    let (r, peak) = bounded(256 * MIB, || load_bytes("dag.gltf", json.as_bytes()));
    let e = r.unwrap_err().to_string();
    assert!(e.contains("1099511627776") && e.contains("triangles"), "{e}");
    assert!(peak < 16 * MIB, "{peak}");
    // 2^64 paths through nodes without a mesh cost nothing to walk.
    let json = one_mesh_gltf(&doubling_nodes(64, "{}"), "0");
    let e = load_bytes("dag0.gltf", json.as_bytes()).unwrap_err();
    assert!(matches!(e, Error::EmptyScene { .. }), "{e}");
    // 2^20 paths into a chain of 5000 nodes: 1 Mi triangles, but 5 G node
    // instances to walk.
    let mut nodes: Vec<String> =
        (0..20).map(|k| format!(r#"{{"children":[{},{}]}}"#, k + 1, k + 1)).collect();
    nodes.extend((20..5020).map(|k| format!(r#"{{"children":[{}]}}"#, k + 1)));
    nodes.push(r#"{"mesh":0}"#.into());
    let json = one_mesh_gltf(&nodes.join(","), "0");
    let e = load_bytes("chain.gltf", json.as_bytes()).unwrap_err().to_string();
    assert!(e.contains("node instances"), "{e}");
    // Within the limit, instancing loads; LoadOptions::max_triangles caps it.
    let json = one_mesh_gltf(&doubling_nodes(3, r#"{"mesh":0}"#), "0");
    let d = Dir::new("instancing");
    let p = d.write("x.gltf", json.as_bytes());
    assert_eq!(Scene::load(&p).unwrap().input_triangles(), 8);
    let small = LoadOptions { max_triangles: 7, ..Default::default() };
    let e = Scene::load_with(&p, &small).unwrap_err().to_string();
    assert!(e.contains('8') && e.contains("max_triangles"), "{e}");
    let p = d.write("x.ply", &ply("ascii"));
    let e = Scene::load_with(&p, &LoadOptions { max_triangles: 3, ..Default::default() })
        .unwrap_err()
        .to_string();
    assert!(e.contains("max_triangles"), "{e}");
    assert!(Scene::load_with(&p, &LoadOptions { max_triangles: 7, ..Default::default() }).is_ok());
    assert!(matches!(
        Scene::load_with(&p, &LoadOptions { max_triangles: u64::MAX, ..Default::default() }),
        Err(Error::InvalidOption { .. })
    ));
}

#[test]
fn gltf_instances_cost_their_triangles_not_their_accessors() {
    // 1 Mi vertices of which one triangle is used, placed by 4000 nodes of
    // one mesh and by 4000 meshes sharing the accessors: read per instance,
    // that is 8 G vertex transforms; read once, 8000 triangles.
    let d = Dir::new("shared");
    let mut data = f32_bytes(&TRI);
    data.resize(12 << 20, 0);
    data.extend([0u16, 1, 2].iter().flat_map(|i| i.to_le_bytes()));
    data.extend([0u8, 0]);
    d.write("v.bin", &data);
    let n = 4000;
    let nodes: Vec<String> =
        (0..2 * n).map(|k| format!(r#"{{"mesh":{}}}"#, if k < n { 0 } else { k - n + 1 })).collect();
    let roots: Vec<String> = (0..2 * n).map(|k| k.to_string()).collect();
    let meshes: Vec<String> = (0..=n)
        .map(|_| r#"{"primitives":[{"attributes":{"POSITION":0},"indices":1}]}"#.to_string())
        .collect();
    let json = format!(
        r#"{{"asset":{{"version":"2.0"}},"scene":0,"scenes":[{{"nodes":[{}]}}],"nodes":[{}],"meshes":[{}],
        "accessors":[{{"bufferView":0,"componentType":5126,"count":{},"type":"VEC3"}},{{"bufferView":1,"componentType":5123,"count":3,"type":"SCALAR"}}],
        "bufferViews":[{{"buffer":0,"byteLength":{}}},{{"buffer":0,"byteOffset":{},"byteLength":6}}],
        "buffers":[{{"byteLength":{},"uri":"v.bin"}}]}}"#,
        roots.join(","),
        nodes.join(","),
        meshes.join(","),
        1 << 20,
        12 << 20,
        12 << 20,
        data.len()
    );
    let p = d.write("shared.gltf", json.as_bytes());
    let t = std::time::Instant::now();
    let s = Scene::load(&p).unwrap();
    assert_eq!(s.input_triangles(), 2 * n as u64);
    assert!(t.elapsed().as_secs() < 30, "{:?}", t.elapsed());
}

#[test]
fn unbounded_lines_are_refused_with_their_line_number() {
    let long = "x".repeat(2 << 20);
    let obj = format!("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n# {long}\nf 1 2 3\n");
    let e = load_bytes("long.obj", obj.as_bytes()).unwrap_err().to_string();
    assert!(e.contains("line 5") && e.contains("longer than"), "{e}");
    let header = format!(
        "ply\nformat ascii 1.0\ncomment {long}\nelement vertex 0\nelement face 0\nproperty list uchar int vertex_indices\nend_header\n"
    );
    let e = load_bytes("long.ply", header.as_bytes()).unwrap_err().to_string();
    assert!(e.contains("line 3") && e.contains("longer than"), "{e}");
    let text = String::from_utf8(ply("ascii")).unwrap();
    let body = text.replacen("3 4 0 1 2 3", &format!("3 4 0 1 2 3 {long}"), 1);
    let e = load_bytes("long.ply", body.as_bytes()).unwrap_err().to_string();
    assert!(e.contains("line 26") && e.contains("longer than"), "{e}");
    // Input without end, under each extension: refused within a bounded read.
    #[cfg(unix)]
    {
        let d = Dir::new("zero");
        for name in ["z.obj", "z.ply", "z.gltf", "z.glb", "z.obj.gz"] {
            let p = d.0.join(name);
            std::os::unix::fs::symlink("/dev/zero", &p).unwrap();
            let (r, peak) = bounded(512 * MIB, || Scene::load(&p));
            assert!(r.is_err(), "{name}");
            assert!(peak < 64 * MIB, "{name}: {peak} bytes");
        }
    }
}

#[test]
fn ply_huge_element_counts_do_not_preallocate_and_short_bodies_say_truncated() {
    for (fmt, body) in
        [("binary_little_endian", f32_bytes(&TRI)), ("ascii", b"0 0 0\n1 0 0\n0 1 0\n".to_vec())]
    {
        let mut f = format!(
            "ply\nformat {fmt} 1.0\nelement vertex 1152921504606846976\nproperty float x\nproperty float y\nproperty float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n"
        )
        .into_bytes();
        f.extend(body);
        let (r, peak) = bounded(256 * MIB, || load_bytes("huge.ply", &f));
        let e = r.unwrap_err().to_string();
        assert!(e.contains("truncated") && e.contains("vertex 3"), "{fmt}: {e}");
        assert!(peak < 16 * MIB, "{fmt}: {peak}");
    }
    // A truncated face list names the face.
    let good = ply("binary_little_endian");
    let e = load_bytes("t.ply", &good[..good.len() - 30]).unwrap_err().to_string();
    assert!(e.contains("truncated") && e.contains("face"), "{e}");
}

/// `members` copies of one gzip member of 1 MiB of `fill`, after a member
/// holding `head`: a small file that inflates to `members` MiB.
fn gzip_bomb(head: &[u8], fill: u8, members: usize) -> Vec<u8> {
    let mut out = gz(head);
    let one = {
        let mut e = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::best());
        e.write_all(&vec![fill; 1 << 20]).unwrap();
        e.finish().unwrap()
    };
    for _ in 0..members {
        out.extend_from_slice(&one);
    }
    out
}

#[test]
fn gzip_bombs_are_refused_within_a_bounded_output() {
    // A glTF read whole: the bound is on memory.
    let bomb = gzip_bomb(b"{", b' ', 300);
    assert!(bomb.len() < 2 * MIB as usize);
    let (r, peak) = bounded(1024 * MIB, || load_bytes("bomb.gltf.gz", &bomb));
    let e = r.unwrap_err().to_string();
    assert!(e.contains("gzip"), "{e}");
    assert!(peak < 300 * MIB, "{peak}");
    // Streamed loaders: the bound is on the bytes inflated.
    let header = b"ply\nformat binary_little_endian 1.0\nelement junk 1000000000000\nproperty uchar a\nelement vertex 0\nproperty float x\nproperty float y\nproperty float z\nelement face 0\nproperty list uchar int vertex_indices\nend_header\n";
    let e = load_bytes("bomb.ply.gz", &gzip_bomb(header, 0, 300)).unwrap_err().to_string();
    assert!(e.contains("gzip"), "{e}");
    let e = load_bytes("bomb.obj.gz", &gzip_bomb(b"# comments\n", b'\n', 300)).unwrap_err().to_string();
    assert!(e.contains("gzip"), "{e}");
    // The ratio is an option; a generous one lets the same input through
    // to its real error.
    let d = Dir::new("bomb");
    let p = d.write("b.obj.gz", &gzip_bomb(b"# comments\n", b'\n', 80));
    let lax = LoadOptions { max_gzip_ratio: 2000, ..Default::default() };
    assert!(matches!(Scene::load_with(&p, &lax), Err(Error::EmptyScene { .. })));
}

#[test]
fn faces_of_fewer_than_three_vertices_are_counted_not_silent() {
    let obj = "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2\nf 1\nf 1 2 3\nf 3\nf 1 2 3 1\n";
    let s = load_bytes("f.obj", obj.as_bytes()).unwrap();
    assert_eq!(s.dropped().skipped_faces, 3);
    // Skipped faces have no ids: the triangles are 0, then 1 and 2 (the
    // second, degenerate, dropped).
    assert_eq!(s.input_triangles(), 3);
    assert_eq!(s.dropped().total(), 1);
    assert_eq!(all_triangles(&s).iter().map(|t| t.0).collect::<Vec<_>>(), vec![0, 1]);
    let text = "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nelement face 5\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n0 1 0\n0\n1 0\n2 0 1\n3 0 1 2\n3 2 1 0\n";
    for (name, bytes) in [("f.ply", text.as_bytes().to_vec()), ("f.ply.gz", gz(text.as_bytes()))] {
        let s = load_bytes(name, &bytes).unwrap();
        assert_eq!(s.dropped().skipped_faces, 3, "{name}");
        assert_eq!(s.input_triangles(), 2, "{name}");
    }
    // glTF: 7 indices make 2 triangles and an incomplete one; a strip of 2.
    let idx: Vec<u8> = [0u16, 1, 2, 0, 2, 1, 0, 0].iter().flat_map(|i| i.to_le_bytes()).collect();
    let mut data = f32_bytes(&TRI);
    data.extend(&idx);
    let json = gltf_doc(
        r#"{"mesh":0}"#,
        "0",
        r#","indices":1},{"attributes":{"POSITION":0},"indices":2,"mode":5"#,
        r#"{"bufferView":0,"componentType":5126,"count":3,"type":"VEC3"},{"bufferView":1,"componentType":5123,"count":7,"type":"SCALAR"},{"bufferView":1,"componentType":5123,"count":2,"type":"SCALAR"}"#,
        r#"{"buffer":0,"byteLength":36},{"buffer":0,"byteOffset":36,"byteLength":16}"#,
        &format!(r#"{{"byteLength":52,"uri":"{}"}}"#, data_uri(&data)),
    );
    let s = load_bytes("f.gltf", json.as_bytes()).unwrap();
    assert_eq!(s.input_triangles(), 2);
    assert_eq!(s.dropped().skipped_faces, 2);
}

fn ascii_ply(vertex_lines: &str, face_lines: &str, faces: usize) -> String {
    format!(
        "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nelement face {faces}\nproperty list uchar int vertex_indices\nend_header\n{vertex_lines}{face_lines}"
    )
}

#[test]
fn ascii_ply_is_parsed_one_element_per_line() {
    let v = "0 0 0\n1 0 0\n0 1 0\n";
    let s = load_bytes("a.ply", ascii_ply(v, "3 0 1 2\n", 1).as_bytes()).unwrap();
    assert_eq!(all_triangles(&s)[0].1[1], [1.0, 0.0, 0.0]);
    // CRLF line ends and blank lines are fine.
    let crlf = ascii_ply(v, "\n3 0 1 2\n\n", 1).replace('\n', "\r\n");
    assert_eq!(load_bytes("a.ply", crlf.as_bytes()).unwrap().input_triangles(), 1);
    for (ply, what) in [
        // An extra value on vertex 1 (line 12) would shift every later value.
        (ascii_ply("0 0 0\n1 0 0 9\n0 1 0\n", "3 0 1 2\n", 1), "line 11"),
        (ascii_ply("0 0 0\n1 0\n0 1 0\n", "3 0 1 2\n", 1), "line 11"),
        (ascii_ply(v, "3 0 1 2 0\n", 1), "line 13"),
        (ascii_ply(v, "3 0 1\n", 1), "line 13"),
        (ascii_ply(v, "3 0 1 2\n", 2), "truncated"),
        (ascii_ply("0 0 zero\n1 0 0\n0 1 0\n", "3 0 1 2\n", 1), "line 10"),
        (ascii_ply(v, "3 0 1 1.5\n", 1), "line 13"),
        (ascii_ply(v, "-3 0 1 2\n", 1), "line 13"),
        (ascii_ply(v, "nan 0 1 2\n", 1), "line 13"),
        (ascii_ply(v, "300 0 1 2\n", 1), "line 13"),
        (ascii_ply(v, "3 0 1 -1\n", 1), "line 13"),
        (ascii_ply(v, "3 0 1 3\n", 1), "line 13"),
        (ascii_ply(v, "3 0 1 2\n", 1).replace("vertex 3", "vertex -3"), "element count"),
        (ascii_ply(v, "3 0 1 2\n", 1).replace("uchar int", "float int"), "list count"),
        (ascii_ply(v, "3 0 1 2\n", 1).replace("uchar int", "uchar float"), "vertex_indices"),
        (ascii_ply(v, "3 0 1 2\n", 1).replace("float z", "quad z"), "line 6"),
    ] {
        let e = load_bytes("a.ply", ply.as_bytes()).map(|s| all_triangles(&s)).unwrap_err().to_string();
        assert!(e.contains(what), "{what}: {e}");
    }
}

#[test]
fn obj_indices_are_checked_and_errors_name_the_line() {
    let v = "v 0 0 0\nv 1 0 0\nv 0 1 0\n";
    // Relative indices count back from the last vertex so far.
    let s = load_bytes("r.obj", format!("{v}f -3 -2 -1\nv 0 0 1\nf -4 -3 -1\nf 1/1/1 2//2 3/3\n").as_bytes())
        .unwrap();
    let t = all_triangles(&s);
    assert_eq!(t.len(), 3);
    assert_eq!(t[1].1[2], [0.0, 0.0, 1.0]);
    for (obj, what) in [
        (format!("{v}f 0 1 2\n"), "line 4"),
        (format!("{v}f 1 2 4\n"), "line 4"),
        (format!("{v}f -4 -3 -2\n"), "line 4"),
        (format!("{v}f 1 2 4294967296\n"), "line 4"),
        (format!("{v}f 1 2 4294967297\n"), "line 4"),
        (format!("{v}f 1 2 99999999999999999999999\n"), "line 4"),
        (format!("{v}f 1 2 -9223372036854775808\n"), "line 4"),
        (format!("{v}f 1 2 x\n"), "line 4"),
        (format!("{v}f 1 2 3/1/1/1\n"), "line 4"),
        (format!("{v}f 1 2 3/x\n"), "line 4"),
        (format!("{v}\nv 1 2\nf 1 2 3\n"), "line 5"),
        (format!("{v}v 1 2 y\nf 1 2 3\n"), "line 4"),
        // A vertex is used before it is defined.
        ("v 0 0 0\nv 1 0 0\nf 1 2 3\nv 0 1 0\n".to_string(), "line 3"),
    ] {
        let e = load_bytes("i.obj", obj.as_bytes()).unwrap_err().to_string();
        assert!(e.contains(what), "{obj:?}: {e}");
    }
    // What a geometry load does not need never stops it: vt/vn indices
    // (not read), colours, w, materials, groups, lines, points, unknown
    // statements and non-UTF-8 names.
    let mut obj = b"mtllib missing.mtl\no a\ng b c\ns off\nusemtl \nv 0 0 0 1 0 0\nv 1 0 0 0\nv 0 1 0\nvt 0 0\nvn 0 0 1\n".to_vec();
    obj.extend(b"l 1 2\np 1\ncstype bezier\n# \xff\xfe\ng \xe9t\xe9\nf 1/9223372036854775807/1 2//9223372036854775807 3\n");
    let s = load_bytes("ok.obj", &obj).unwrap();
    assert_eq!(s.input_triangles(), 1);
    assert_eq!(s.dropped(), mlbvh::DropStats::default());
}

#[test]
fn ply_elements_without_properties_and_glb_headers_are_bounded() {
    // 2^60 elements with nothing in them take no time at all.
    let mut f = b"ply\nformat binary_little_endian 1.0\nelement nothing 1152921504606846976\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n".to_vec();
    f.extend(f32_bytes(&TRI));
    f.push(3);
    f.extend([0i32, 1, 2].iter().flat_map(|i| i.to_le_bytes()));
    assert_eq!(load_bytes("n.ply", &f).unwrap().input_triangles(), 1);
    // GLB headers and chunk lengths that do not fit the file.
    let json = one_mesh_gltf(r#"{"mesh":0}"#, "0");
    let glb = |total: u32, json_len: u32| {
        let mut b = b"glTF".to_vec();
        b.extend(2u32.to_le_bytes());
        b.extend(total.to_le_bytes());
        b.extend(json_len.to_le_bytes());
        b.extend(b"JSON");
        b.extend(json.as_bytes());
        b
    };
    let good = (12 + 8 + json.len()) as u32;
    assert_eq!(load_bytes("g.glb", &glb(good, json.len() as u32)).unwrap().input_triangles(), 1);
    for (total, json_len) in [
        (0, json.len() as u32),
        (11, 5),
        (good + 100, json.len() as u32),
        (good, json.len() as u32 + 1),
        (good, u32::MAX),
    ] {
        let e = load_bytes("g.glb", &glb(total, json_len));
        assert!(e.is_err(), "{total} {json_len}");
    }
    let mut short = glb(good, json.len() as u32);
    short.truncate(10);
    assert!(load_bytes("g.glb", &short).is_err());
}

/// `Scene::files` names every file a load read: the scene file, then a
/// glTF's buffer files as resolved, so an output can be checked against
/// them.
#[test]
fn a_scene_names_the_files_it_read() {
    let gltf = common::data("good/clearcoat/ClearCoatTest.gltf");
    let s = Scene::load(&gltf).unwrap();
    let bin = common::data("good/clearcoat/ClearCoatTest.bin").canonicalize().unwrap();
    assert_eq!(s.files(), [gltf, bin]);
    let ply = common::data("good/dragon_vrip_res4.ply.gz");
    assert_eq!(Scene::load(&ply).unwrap().files(), [ply]);
}

/// Every triangle of a scene, ids and bits, as one xxh3 digest.
fn digest(s: &Scene) -> u64 {
    let mut h = xxhash_rust::xxh3::Xxh3::new();
    s.for_each_chunk(&mut |c| {
        for (t, id) in c.triangles.iter().zip(c.ids) {
            h.update(&id.to_le_bytes());
            h.update(bytemuck::bytes_of(t));
        }
        Ok(())
    })
    .unwrap();
    h.digest()
}

/// The bundled glTF gives the same triangles, bit for bit, as the loader
/// that decoded whole accessors did (digest taken before it changed).
#[test]
fn gltf_bundled_triangles_are_bit_identical() {
    let s = Scene::load(data("good/clearcoat/ClearCoatTest.gltf")).unwrap();
    assert_eq!(s.input_triangles(), 37_116);
    assert_eq!(digest(&s), 0xed36_7f01_0bf8_918e);
}

/// One view of 1 Mi vertices (12 MiB, the first triangle used) and three
/// u16 indices after it, read by `accessors` distinct POSITION accessors,
/// each in its own mesh placed `placed` times.
fn aliased_accessors_gltf(d: &Dir, accessors: usize, placed: usize) -> PathBuf {
    let mut data = f32_bytes(&TRI);
    data.resize(12 << 20, 0);
    data.extend([0u16, 1, 2].iter().flat_map(|i| i.to_le_bytes()));
    data.extend([0u8, 0]);
    d.write("v.bin", &data);
    let nodes: Vec<String> =
        (0..accessors * placed).map(|k| format!(r#"{{"mesh":{}}}"#, k / placed)).collect();
    let roots: Vec<String> = (0..accessors * placed).map(|k| k.to_string()).collect();
    let meshes: Vec<String> = (0..accessors)
        .map(|k| format!(r#"{{"primitives":[{{"attributes":{{"POSITION":{k}}},"indices":{accessors}}}]}}"#))
        .collect();
    let mut acc: Vec<String> = (0..accessors)
        .map(|_| format!(r#"{{"bufferView":0,"componentType":5126,"count":{},"type":"VEC3"}}"#, 1 << 20))
        .collect();
    acc.push(r#"{"bufferView":1,"componentType":5123,"count":3,"type":"SCALAR"}"#.into());
    let json = format!(
        r#"{{"asset":{{"version":"2.0"}},"scene":0,"scenes":[{{"nodes":[{}]}}],"nodes":[{}],"meshes":[{}],"accessors":[{}],
        "bufferViews":[{{"buffer":0,"byteLength":{}}},{{"buffer":0,"byteOffset":{},"byteLength":6}}],
        "buffers":[{{"byteLength":{},"uri":"v.bin"}}]}}"#,
        roots.join(","),
        nodes.join(","),
        meshes.join(","),
        acc.join(","),
        12 << 20,
        12 << 20,
        data.len()
    );
    d.write(&format!("a{accessors}x{placed}.gltf"), json.as_bytes())
}

#[test]
fn gltf_accessor_reads_follow_the_triangles_not_the_accessor_counts() {
    let d = Dir::new("aliased");
    // 40 accessors of 1 Mi vertices each, every mesh placed twice: 80
    // triangles (decoded whole and kept for the second instance, 480 MB).
    let p = aliased_accessors_gltf(&d, 40, 2);
    let (s, peak) = bounded(2048 * MIB, || Scene::load(&p));
    assert_eq!(s.unwrap().input_triangles(), 80);
    // The 12 MiB buffer is read whole; nothing in proportion to the accessors.
    assert!(peak < 16 * MIB, "{peak} bytes");
    // 1000 accessors used once each: 1000 triangles (12 GB decoded, once
    // each, seconds).
    let p = aliased_accessors_gltf(&d, 1000, 1);
    let t = std::time::Instant::now();
    let (s, peak) = bounded(2048 * MIB, || Scene::load(&p));
    assert_eq!(s.unwrap().input_triangles(), 1000);
    assert!(peak < 16 * MIB, "{peak} bytes");
    assert!(t.elapsed().as_secs_f64() < 2.0, "{:?}", t.elapsed());
}

#[test]
fn gltf_sparse_accessors_substitute_by_index() {
    // 8 vertices (x = k); sparse u16 indices 1, 4, 6 take values with
    // y = 10, 40, 60; nine indices use every vertex once.
    let mut data: Vec<u8> = (0..8).flat_map(|k| f32_bytes(&[k as f32, 0.0, 0.0])).collect();
    for k in [1u16, 4, 6] {
        data.extend(k.to_le_bytes());
    }
    data.extend([0, 0]);
    for k in [1, 4, 6] {
        data.extend(f32_bytes(&[k as f32, 10.0 * k as f32, 0.0]));
    }
    let idx_at = data.len();
    data.extend([0u16, 1, 2, 3, 4, 5, 5, 6, 7].iter().flat_map(|i| i.to_le_bytes()));
    let json = gltf_doc(
        r#"{"mesh":0}"#,
        "0",
        r#","indices":1"#,
        r#"{"bufferView":0,"componentType":5126,"count":8,"type":"VEC3","sparse":{"count":3,"indices":{"bufferView":1,"componentType":5123},"values":{"bufferView":1,"byteOffset":8}}},
            {"bufferView":2,"componentType":5123,"count":9,"type":"SCALAR"}"#,
        &format!(
            r#"{{"buffer":0,"byteLength":96}},{{"buffer":0,"byteOffset":96,"byteLength":44}},{{"buffer":0,"byteOffset":{idx_at},"byteLength":18}}"#
        ),
        &format!(r#"{{"byteLength":{},"uri":"{}"}}"#, data.len(), data_uri(&data)),
    );
    let s = load_bytes("sparse.gltf", json.as_bytes()).unwrap();
    let y = |k: usize| if [1, 4, 6].contains(&k) { 10.0 * k as f32 } else { 0.0 };
    let v = |k: usize| [k as f32, y(k), 0.0];
    let t = all_triangles(&s);
    assert_eq!(
        t.iter().map(|t| t.1).collect::<Vec<_>>(),
        [[v(0), v(1), v(2)], [v(3), v(4), v(5)], [v(5), v(6), v(7)]]
    );
}

/// Runs `f` on a thread of its own and waits at most `secs` for it: a
/// hang fails the test (the thread is left behind) instead of stalling it.
fn within<T: Send + 'static>(secs: u64, f: impl FnOnce() -> T + Send + 'static) -> T {
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let _ = tx.send(f());
    });
    rx.recv_timeout(std::time::Duration::from_secs(secs))
        .unwrap_or_else(|_| panic!("still running after {secs} s"))
}

/// A doubling DAG of `levels` over mesh 0 (one primitive of `vertices`
/// vertices, fewer than 3: no triangle, one skipped face), beside root
/// node `levels + 1` holding mesh 1 (one triangle).
fn skipped_dag_gltf(levels: usize, vertices: usize, component: u32) -> String {
    let mut nodes: Vec<String> =
        (0..levels).map(|k| format!(r#"{{"children":[{},{}]}}"#, k + 1, k + 1)).collect();
    nodes.push(r#"{"mesh":0}"#.into());
    nodes.push(r#"{"mesh":1}"#.into());
    format!(
        r#"{{"asset":{{"version":"2.0"}},"scene":0,"scenes":[{{"nodes":[0,{}]}}],"nodes":[{}],
        "meshes":[{{"primitives":[{{"attributes":{{"POSITION":0}}}}]}},{{"primitives":[{{"attributes":{{"POSITION":1}}}}]}}],
        "accessors":[{{"bufferView":0,"componentType":{component},"count":{vertices},"type":"VEC3"}},{{"bufferView":0,"componentType":5126,"count":3,"type":"VEC3"}}],
        "bufferViews":[{{"buffer":0,"byteLength":36}}],"buffers":[{{"byteLength":36,"uri":"{}"}}]}}"#,
        levels + 1,
        nodes.join(","),
        data_uri(&f32_bytes(&TRI))
    )
}

#[test]
fn gltf_instanced_skipped_faces_are_counted_not_walked() {
    // 2^29 instances of a one-vertex primitive (a 1 KB file): walked one
    // by one, minutes; counted, nothing.
    let s = within(20, || load_bytes("skip29.gltf", skipped_dag_gltf(29, 1, 5126).as_bytes())).unwrap();
    assert_eq!(s.input_triangles(), 1);
    assert_eq!(s.dropped().skipped_faces, 1 << 29);
    // 2^64 of them saturate the count.
    let s = within(20, || load_bytes("skip64.gltf", skipped_dag_gltf(64, 2, 5126).as_bytes())).unwrap();
    assert_eq!(s.dropped().skipped_faces, u64::MAX);
    // A primitive that is never walked is still checked.
    let e = within(20, || load_bytes("skipbad.gltf", skipped_dag_gltf(29, 1, 5123).as_bytes()))
        .unwrap_err()
        .to_string();
    assert!(e.contains("mesh 0 primitive 0") && e.contains("POSITION"), "{e}");
    // The walk is bounded by the triangles it places: 2^10 paths into a
    // chain of 20 nodes over one triangle is 1024 triangles and over 40
    // steps each.
    let mut nodes: Vec<String> =
        (0..10).map(|k| format!(r#"{{"children":[{},{}]}}"#, k + 1, k + 1)).collect();
    nodes.extend((10..30).map(|k| format!(r#"{{"children":[{}]}}"#, k + 1)));
    nodes.push(r#"{"mesh":0}"#.into());
    let e =
        load_bytes("chain20.gltf", one_mesh_gltf(&nodes.join(","), "0").as_bytes()).unwrap_err().to_string();
    assert!(e.contains("node instances") && e.contains("1024 triangles"), "{e}");
}

#[test]
fn gltf_json_is_counted_before_it_is_parsed() {
    // 5 M empty nodes: 15 MB of JSON, 15 KB gzipped, over a GB parsed.
    let json = format!(r#"{{"asset":{{"version":"2.0"}},"nodes":[{}{{}}]}}"#, "{},".repeat(5_000_000 - 1));
    let packed = gz(json.as_bytes());
    assert!(packed.len() < 100_000, "{}", packed.len());
    let (r, peak) = bounded(2048 * MIB, || load_bytes("nodes.gltf.gz", &packed));
    let e = r.unwrap_err().to_string();
    assert!(peak < 64 * MIB, "{peak} bytes: {e}");
    let cap = mlbvh::scene::GLTF_MAX_JSON_ITEMS.to_string();
    assert!(
        e.contains("JSON has 10000005 objects") && e.contains(&cap) && e.contains("max_gltf_json_items"),
        "{e}"
    );
    // The same JSON in a GLB.
    let mut glb = b"glTF".to_vec();
    glb.extend(2u32.to_le_bytes());
    glb.extend(((12 + 8 + json.len()) as u32).to_le_bytes());
    glb.extend((json.len() as u32).to_le_bytes());
    glb.extend(b"JSON");
    glb.extend(json.as_bytes());
    let (r, peak) = bounded(2048 * MIB, || load_bytes("nodes.glb", &glb));
    let e = r.unwrap_err().to_string();
    assert!(peak < 64 * MIB && e.contains("JSON has 10000005 objects"), "{peak} bytes: {e}");
    drop((json, glb));
    // 17 items: 3 objects and 5 members at the top, 3 nodes (objects and
    // elements) and node 0's 3 members, 2 extensionsUsed elements. Strings
    // (an escaped quote too) and the numbers of children and matrix do not
    // count.
    let json = r#"{"asset":{"version":"2.0"},"nodes":[{"name":"a\"{[,:","children":[1,2],"matrix":[1,0,0,0,0,1,0,0,0,0,1,0,0,0,0,1]},{},{}],
        "extensionsUsed":["x,{","y"]}"#;
    let d = Dir::new("items");
    let p = d.write("items.gltf", json.as_bytes());
    let at = |cap: u64| {
        Scene::load_with(&p, &LoadOptions { max_gltf_json_items: cap, ..Default::default() })
            .unwrap_err()
            .to_string()
    };
    assert!(at(17).contains("no valid triangles"), "{}", at(17));
    assert!(at(16).contains("JSON has 17 objects, members and array elements, more than 16"), "{}", at(16));
    // A .gltf of more than 256 MiB is not read past that.
    let p = d.write("big.gltf.gz", &gzip_bomb(b"{", b' ', 300));
    let lax = LoadOptions { max_gzip_ratio: 2000, ..Default::default() };
    let (r, peak) = bounded(2048 * MIB, || Scene::load_with(&p, &lax));
    let e = r.unwrap_err().to_string();
    assert!(e.contains("longer than 268435456 bytes"), "{e}");
    assert!(peak < 600 * MIB, "{peak} bytes");
}

#[test]
fn gltf_sparse_index_checks_cost_at_most_the_buffers() {
    // 1 Mi strictly increasing u32 sparse indices (4 MiB), read by 200
    // accessors at offsets 0, 4, 8, ...: each a different run to check, 800
    // MiB of index reads in all from a 28 MiB buffer.
    let d = Dir::new("sparse-alias");
    let n: usize = 1 << 20;
    let mut data = f32_bytes(&TRI);
    data.resize(12 * n, 0);
    data.extend((0..n as u32).flat_map(|i| i.to_le_bytes()));
    data.resize(data.len() + 12 * n, 0);
    data.extend([0u16, 1, 2].iter().flat_map(|i| i.to_le_bytes()));
    data.extend([0u8, 0]);
    d.write("s.bin", &data);
    let k = 200;
    let idx = k;
    let nodes: Vec<String> = (0..k).map(|m| format!(r#"{{"mesh":{m}}}"#)).collect();
    let roots: Vec<String> = (0..k).map(|m| m.to_string()).collect();
    let meshes: Vec<String> = (0..k)
        .map(|m| format!(r#"{{"primitives":[{{"attributes":{{"POSITION":{m}}},"indices":{idx}}}]}}"#))
        .collect();
    let mut acc: Vec<String> = (0..k)
        .map(|m| {
            format!(
                r#"{{"bufferView":0,"componentType":5126,"count":{n},"type":"VEC3","sparse":{{"count":{},"indices":{{"bufferView":1,"byteOffset":{},"componentType":5125}},"values":{{"bufferView":2}}}}}}"#,
                n - m,
                4 * m
            )
        })
        .collect();
    acc.push(r#"{"bufferView":3,"componentType":5123,"count":3,"type":"SCALAR"}"#.into());
    let json = format!(
        r#"{{"asset":{{"version":"2.0"}},"scene":0,"scenes":[{{"nodes":[{}]}}],"nodes":[{}],"meshes":[{}],"accessors":[{}],
        "bufferViews":[{{"buffer":0,"byteLength":{}}},{{"buffer":0,"byteOffset":{},"byteLength":{}}},{{"buffer":0,"byteOffset":{},"byteLength":{}}},{{"buffer":0,"byteOffset":{},"byteLength":6}}],
        "buffers":[{{"byteLength":{},"uri":"s.bin"}}]}}"#,
        roots.join(","),
        nodes.join(","),
        meshes.join(","),
        acc.join(","),
        12 * n,
        12 * n,
        4 * n,
        16 * n,
        12 * n,
        28 * n,
        data.len()
    );
    let p = d.write("alias.gltf", json.as_bytes());
    let t = std::time::Instant::now();
    let (r, peak) = bounded(2048 * MIB, || Scene::load(&p));
    let e = match r {
        Ok(s) => panic!("loaded {} triangles in {:?}", s.input_triangles(), t.elapsed()),
        Err(e) => e.to_string(),
    };
    assert!(e.contains("sparse") && e.contains("share index data"), "{e}");
    assert!(peak < 40 * MIB, "{peak} bytes");
    assert!(t.elapsed().as_secs_f64() < 2.0, "{:?}", t.elapsed());
}

#[test]
fn gltf_buffers_naming_one_file_read_it_once() {
    // 100 buffers name one 12 MiB file (and, on Unix, 20 hard links to
    // it): read per buffer, 1.4 GB.
    let d = Dir::new("one-file");
    let mut data = f32_bytes(&TRI);
    data.resize(12 << 20, 0);
    let bin = d.write("scene/v.bin", &data);
    let mut uris: Vec<String> =
        (0..100).map(|k| if k % 2 == 0 { "v.bin".into() } else { "./v.bin".into() }).collect();
    #[cfg(unix)]
    for k in 0..20 {
        std::fs::hard_link(&bin, d.0.join(format!("scene/h{k}.bin"))).unwrap();
        uris.push(format!("h{k}.bin"));
    }
    let buffers: Vec<String> =
        uris.iter().map(|u| format!(r#"{{"byteLength":{},"uri":"{u}"}}"#, data.len())).collect();
    let views: Vec<String> =
        (0..uris.len()).map(|k| format!(r#"{{"buffer":{k},"byteLength":36}}"#)).collect();
    let json = gltf_doc(
        r#"{"mesh":0}"#,
        "0",
        "",
        &format!(r#"{{"bufferView":{},"componentType":5126,"count":3,"type":"VEC3"}}"#, uris.len() - 1),
        &views.join(","),
        &buffers.join(","),
    );
    let p = d.write("scene/one.gltf", json.as_bytes());
    let (s, peak) = bounded(2048 * MIB, || Scene::load(&p));
    let s = s.unwrap();
    assert_eq!(all_triangles(&s)[0].1[1], [1.0, 0.0, 0.0]);
    assert!(peak < 16 * MIB, "{peak} bytes");
    // Each file as resolved, once: the scene, v.bin, then the links.
    assert_eq!(s.files().len(), 2 + (uris.len() - 100), "{:?}", s.files());
    assert_eq!(s.files()[1], bin.canonicalize().unwrap());
}
