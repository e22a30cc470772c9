//! Every input the fuzz targets (`fuzz/`) crashed, hung or blew memory on,
//! replayed through the same harness (`fuzz/harness.rs`): they live in
//! `tests/data/fuzz/<target>/`, one file each, and must now pass. The
//! seed corpora in `fuzz/corpus/` are replayed too.

#[path = "../fuzz/harness.rs"]
mod harness;

use std::path::Path;

fn replay(target: &str, run: fn(&[u8])) {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut n = 0;
    for dir in [root.join("tests/data/fuzz").join(target), root.join("fuzz/corpus").join(target)] {
        let Ok(entries) = std::fs::read_dir(&dir) else { continue };
        let mut files: Vec<_> =
            entries.filter_map(|e| e.ok()).map(|e| e.path()).filter(|p| p.is_file()).collect();
        files.sort();
        for f in files {
            let bytes = std::fs::read(&f).unwrap();
            eprintln!("{target}: {}", f.display());
            run(&bytes);
            n += 1;
        }
    }
    assert!(n > 0, "no inputs for {target}");
}

#[test]
fn mlbvh_file_inputs() {
    replay("mlbvh_file", harness::mlbvh_file);
}

#[test]
fn ray_inputs() {
    replay("rays", harness::rays);
}

#[test]
fn obj_inputs() {
    replay("obj", |b| harness::load_scene(b, "input.obj"));
}

#[test]
fn ply_inputs() {
    replay("ply", |b| harness::load_scene(b, "input.ply"));
}

#[test]
fn gltf_inputs() {
    replay("gltf", |b| harness::load_scene(b, "input.gltf"));
}

#[test]
fn glb_inputs() {
    replay("glb", |b| harness::load_scene(b, "input.glb"));
}

#[test]
fn gzip_inputs() {
    replay("gzip", harness::load_gzip);
}
