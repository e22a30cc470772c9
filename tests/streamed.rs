//! Streamed scenes (`scene::StreamedScene`): the same triangles, ids and
//! drops as a loaded scene, pass after pass, over many (smaller) chunks,
//! and the bytes a pass holds counted; the
//! same `.mlbvh` file; a reader's error stops the pass (no hang); a file
//! that changes between passes is an error.

mod common;

use mlbvh::builder::file::{BuildOptions, build_file};
use mlbvh::scene::{CHUNK_TRIANGLES, STREAM_CHUNK_TRIANGLES, StreamedScene};
use mlbvh::{Device, Error, NoProgress, Scene, TriangleSource};
use std::io::Write;
use std::path::PathBuf;

fn tmp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("mlbvh-streamed-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

/// Every triangle's id and bits, in order, and the chunks' sizes.
type Bits = (Vec<(u32, [[u32; 3]; 3])>, Vec<usize>);

/// Every triangle of `s` and its chunks' sizes.
fn chunks(s: &dyn TriangleSource) -> Bits {
    let (mut v, mut sizes) = (Vec::new(), Vec::new());
    s.for_each_chunk(&mut |c| {
        v.extend(c.ids.iter().zip(c.triangles).map(|(&id, t)| (id, t.v.map(|p| p.map(f32::to_bits)))));
        sizes.push(c.triangles.len());
        Ok(())
    })
    .unwrap();
    (v, sizes)
}

/// A binary little-endian PLY of `n` triangles (three vertices each, every
/// 1000th degenerate so that ids skip), with a vertex property before x.
fn big_ply(n: usize) -> Vec<u8> {
    let mut out = Vec::new();
    write!(
        out,
        "ply\nformat binary_little_endian 1.0\nelement vertex {}\nproperty uchar tag\nproperty float x\n\
         property float y\nproperty float z\nelement face {n}\nproperty list uchar int vertex_indices\nend_header\n",
        3 * n
    )
    .unwrap();
    for i in 0..n {
        let (x, y) = ((i % 1024) as f32, (i / 1024) as f32);
        let third = if i % 1000 == 0 { [x, y, 0.0] } else { [x + 0.5, y + 1.0, 0.25] };
        for v in [[x, y, 0.0], [x + 1.0, y, 0.0], third] {
            out.push(7);
            for c in v {
                out.extend_from_slice(&c.to_le_bytes());
            }
        }
    }
    for i in 0..n as i32 {
        out.push(3);
        for k in 0..3 {
            out.extend_from_slice(&(3 * i + k).to_le_bytes());
        }
    }
    out
}

#[test]
fn streamed_scenes_give_the_loaded_scenes_chunks_pass_after_pass() {
    let big = tmp("big.ply");
    std::fs::write(&big, big_ply(CHUNK_TRIANGLES + 300_000)).unwrap();
    let files: Vec<PathBuf> =
        ["good/bunny.obj", "good/dragon_vrip_res4.ply.gz", "good/clearcoat/ClearCoatTest.gltf"]
            .iter()
            .map(|f| common::data(f))
            .chain([big.clone()])
            .collect();
    for f in &files {
        let loaded = Scene::load(f).unwrap();
        let streamed = StreamedScene::open(f, &Default::default()).unwrap();
        assert_eq!(streamed.len(), loaded.len_kept(), "{}", f.display());
        assert_eq!(streamed.input_triangles(), loaded.input_triangles());
        assert_eq!(streamed.dropped(), loaded.dropped());
        assert_eq!(streamed.files(), loaded.files());
        let want = chunks(&loaded).0;
        let (got, sizes) = chunks(&streamed);
        assert!(got == want, "{}: triangles differ", f.display());
        assert!(chunks(&streamed).0 == want, "{}: a second pass differs", f.display());
        // Smaller chunks than a loaded scene's, all full but the last.
        let full = STREAM_CHUNK_TRIANGLES;
        assert!(
            sizes.iter().rev().skip(1).all(|&n| n == full) && sizes.iter().all(|&n| (1..=full).contains(&n))
        );
    }
    let streamed = StreamedScene::open(&big, &Default::default()).unwrap();
    let sizes = chunks(&streamed).1;
    assert!(sizes.len() > CHUNK_TRIANGLES / STREAM_CHUNK_TRIANGLES, "{} chunks", sizes.len());
    // The loader's vertex array (3 vertices a triangle, 12 bytes each, grown
    // by doubling) and three chunks in flight.
    let verts = 3 * (CHUNK_TRIANGLES + 300_000) as u64 * 12;
    let chunks_bytes = 3 * STREAM_CHUNK_TRIANGLES as u64 * 40;
    assert!(
        (verts + chunks_bytes..=2 * verts + chunks_bytes).contains(&streamed.pass_bytes()),
        "{}",
        streamed.pass_bytes()
    );
    assert_eq!(streamed.dropped().degenerate, (CHUNK_TRIANGLES as u64 + 300_000).div_ceil(1000));
    std::fs::remove_file(big).ok();
}

#[test]
fn a_streamed_scene_builds_the_loaded_scenes_file() {
    let f = common::data("good/dragon_vrip_res4.ply.gz");
    let (a, b) = (tmp("loaded.mlbvh"), tmp("streamed.mlbvh"));
    let o = BuildOptions::default();
    build_file(&Device::cpu(4 << 20), &Scene::load(&f).unwrap(), &o, &a, &NoProgress).unwrap();
    let s = StreamedScene::open(&f, &Default::default()).unwrap();
    build_file(&Device::cpu(4 << 20), &s, &o, &b, &NoProgress).unwrap();
    assert!(std::fs::read(&a).unwrap() == std::fs::read(&b).unwrap(), "files differ");
    std::fs::remove_file(a).ok();
    std::fs::remove_file(b).ok();
}

#[test]
fn a_readers_error_stops_the_pass_and_a_changed_file_is_an_error() {
    let p = tmp("changing.ply");
    std::fs::write(&p, big_ply(CHUNK_TRIANGLES + 10)).unwrap();
    let s = StreamedScene::open(&p, &Default::default()).unwrap();
    // The reader fails on the first chunk: that error, and the parse,
    // blocked on the next chunk, ends.
    let mut calls = 0;
    let e = s
        .for_each_chunk(&mut |_| {
            calls += 1;
            Err(Error::InvalidOption { name: "test", what: "stop".into() })
        })
        .unwrap_err();
    assert!(matches!(e, Error::InvalidOption { name: "test", .. }), "{e}");
    assert_eq!(calls, 1);
    // The file changes under the scene: the next pass says so.
    std::fs::write(&p, big_ply(1000)).unwrap();
    let e = s.for_each_chunk(&mut |_| Ok(())).unwrap_err().to_string();
    assert!(e.contains("changed while streamed"), "{e}");
    std::fs::write(&p, b"ply\nformat ascii 1.0\nend_header\n").unwrap();
    assert!(s.for_each_chunk(&mut |_| Ok(())).is_err());
    assert!(StreamedScene::open(&p, &Default::default()).is_err());
    std::fs::remove_file(p).ok();
}
