//! Deterministic mutation testing of the loaders: truncated files, flipped
//! bytes and altered JSON numbers must give an error or a load, never a
//! panic.

mod common;

use common::XorShift;
use std::path::Path;

fn mutate_and_load(file: &str, companions: &[&str], head: Option<usize>, variants: usize) {
    let src = common::data(file);
    let name = src.file_name().unwrap().to_string_lossy().to_string();
    let dir = std::env::temp_dir().join(format!("mlbvh-mut-{}-{}", std::process::id(), name));
    std::fs::create_dir_all(&dir).unwrap();
    for c in companions {
        let from = common::data(c);
        std::fs::copy(&from, dir.join(from.file_name().unwrap())).unwrap();
    }
    let mut data = std::fs::read(&src).unwrap();
    if let Some(h) = head {
        data.truncate(h);
    }
    let out = dir.join(&name);
    let mut rng = XorShift(0x5eed ^ data.len() as u64);
    for i in 0..variants {
        let mut d = data.clone();
        match i % 3 {
            0 => d.truncate(rng.next() as usize % (d.len() + 1)),
            1 if name.ends_with(".gltf") => {
                let digits: Vec<usize> = (0..d.len()).filter(|&k| d[k].is_ascii_digit()).collect();
                let p = digits[rng.next() as usize % digits.len()];
                let r = rng.next();
                d[p] = b'0' + (r % 10) as u8;
                if r >> 40 & 1 == 0 {
                    d.insert(p, b'9');
                }
            }
            _ => {
                for _ in 0..1 + i % 5 {
                    let r = rng.next();
                    let p = r as usize % d.len();
                    d[p] = (r >> 32) as u8;
                }
            }
        }
        std::fs::write(&out, &d).unwrap();
        let r = std::panic::catch_unwind(|| mlbvh::Scene::load(Path::new(&out)).map(|s| s.len_kept()));
        if let Ok(Err(e)) = &r {
            assert!(!e.to_string().contains('\n'), "{name} variant {i}: {e}");
        }
        assert!(r.is_ok(), "{name} variant {i} panicked");
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn gltf_mutations_never_panic() {
    mutate_and_load("good/clearcoat/ClearCoatTest.gltf", &["good/clearcoat/ClearCoatTest.bin"], None, 600);
    mutate_and_load("bad/IndexOutOfRange.gltf", &["bad/IndexOutOfRange.bin"], None, 300);
    mutate_and_load("bad/BoxWithInfinites.glb", &[], None, 300);
}

#[test]
fn obj_and_ply_mutations_never_panic() {
    mutate_and_load("good/bunny.obj", &[], Some(60_000), 300);
    mutate_and_load("good/dragon_vrip_res4.ply.gz", &[], None, 300);
}

#[path = "common/parts.rs"]
mod parts;

/// Random bytes of a `.mlbvh` changed and every checksum recomputed (a
/// hostile file, not a damaged one): open, verify and the CPU tracer give
/// an error or a result, never a panic or a hang. Half the variants hit
/// block sections, the rest the header, top tree and table.
#[test]
fn mlbvh_with_checksums_recomputed_never_panics_or_hangs() {
    use mlbvh::builder::file::{BuildOptions, build_file};
    use mlbvh::{Device, NoProgress};
    let dir = std::env::temp_dir().join(format!("mlbvh-mut-{}-mlbvh", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let src = dir.join("soup.mlbvh");
    let soup = mlbvh::scene::synthetic::Soup::new(30_000, 7);
    let options = BuildOptions::default();
    build_file(&Device::cpu(4 << 20), &soup, &options, &src, &NoProgress).unwrap();
    let bytes = std::fs::read(&src).unwrap();
    let whole = parts::Parts::of(&bytes);
    let (lo, hi) =
        (glam::Vec3::from_array(whole.header.scene_min), glam::Vec3::from_array(whole.header.scene_max));
    let rays = common::camera_rays(40, 30, lo, hi);
    let table_end = 256 + 32 * whole.header.top_nodes as usize + 64 * whole.header.blocks as usize;
    let mut rng = XorShift(0x6d6c6276);
    let out = dir.join("bad.mlbvh");
    for i in 0..400 {
        let mut d = bytes.clone();
        for _ in 0..1 + i % 4 {
            let r = rng.next();
            let at = if i % 2 == 0 {
                let e = whole.table[(r >> 8) as usize % whole.table.len()];
                (e.offset + (r >> 24) % e.length) as usize
            } else {
                (r >> 8) as usize % table_end
            };
            d[at] = (r >> 56) as u8;
        }
        parts::rechecksum(&mut d);
        std::fs::write(&out, &d).unwrap();
        let (tx, rx) = std::sync::mpsc::channel();
        let (path, rays) = (out.clone(), rays.clone());
        std::thread::spawn(move || {
            let r = std::panic::catch_unwind(|| {
                let f = mlbvh::format::MlbvhFile::open(&path)?;
                let v = f.verify();
                let t = mlbvh::trace::Tracer::new(
                    &f,
                    &Device::cpu(mlbvh::DEFAULT_BUDGET_BYTES),
                    Default::default(),
                )?
                .trace(&rays, mlbvh::trace::Query::Closest)
                .map(|_| ());
                v.and(t)
            });
            let _ = tx.send(r.map_err(|_| ()).map(|r| r.err().map(|e| e.to_string())));
        });
        match rx.recv_timeout(std::time::Duration::from_secs(60)) {
            Ok(Ok(Some(e))) => assert!(!e.contains('\n'), "variant {i}: {e}"),
            Ok(Ok(None)) => {}
            Ok(Err(())) => panic!("variant {i} panicked"),
            Err(_) => panic!("variant {i} hangs"),
        }
    }
    std::fs::remove_dir_all(&dir).ok();
}
