//! Deterministic mutation testing of the loaders: truncated files, flipped
//! bytes and altered JSON numbers must give an error or a load, never a
//! panic.

mod common;

use std::path::Path;

struct XorShift(u64);
impl XorShift {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        self.0
    }
}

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
