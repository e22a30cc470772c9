//! The scene a verb reads: a file or `synthetic:N[:SEED]`, within a
//! triangle cap that memory sets unless `--max-triangles` does.

use mlbvh::scene::synthetic::Soup;
use mlbvh::{Scene, TriangleSource};
use std::path::{Path, PathBuf};

/// Bytes of memory one input triangle takes through a whole build, for
/// the default of `--max-triangles`: the scene holds 40, and the build
/// about 55 more (`/usr/bin/time -v` on `build --backend cpu`: a 2M
/// triangle grid PLY at 408 MB peak, 4M at 596 MB, 8M at 948 MB, so about
/// 90 bytes a triangle over some 200 MB of fixed cost; `synthetic:N`,
/// which holds no scene, at 318 MB for 2M and 631 MB for 8M, 53 bytes a
/// triangle). 128 leaves room for the rest (GPU staging, the page cache).
const BYTES_PER_TRIANGLE: u64 = 128;

/// A `--max-triangles` value: 1..=2^32-1.
pub fn parse_max_triangles(s: &str) -> Result<u64, String> {
    let max = mlbvh::scene::MAX_TRIANGLE_IDS;
    match s.trim().replace('_', "").parse::<u64>() {
        Ok(n) if (1..=max).contains(&n) => Ok(n),
        _ => Err(format!("{s:?} is not a number of triangles in 1..={max}")),
    }
}

/// Physical memory (Linux: MemTotal), where it is known.
fn physical_memory() -> Option<u64> {
    let info = std::fs::read_to_string("/proc/meminfo").ok()?;
    let kib: u64 = info
        .lines()
        .find_map(|l| l.strip_prefix("MemTotal:"))?
        .trim()
        .strip_suffix("kB")?
        .trim()
        .parse()
        .ok()?;
    kib.checked_mul(1024)
}

/// The triangle cap of a scene load: `--max-triangles`, or what physical
/// memory holds at [`BYTES_PER_TRIANGLE`] (the id limit where memory is
/// not known).
#[derive(Clone, Copy)]
pub struct Cap {
    max: u64,
    given: bool,
    /// Physical memory, where known: what a default cap came from.
    memory: Option<u64>,
}

impl Cap {
    pub fn new(given: Option<u64>) -> Cap {
        let ids = mlbvh::scene::MAX_TRIANGLE_IDS;
        let memory = physical_memory();
        match given {
            Some(max) => Cap { max, given: true, memory },
            None => Cap {
                max: memory.map_or(ids, |m| (m / BYTES_PER_TRIANGLE).clamp(1, ids)),
                given: false,
                memory,
            },
        }
    }
    /// The cap as a message says it: the flag, the number, and where a
    /// default came from.
    fn describe(&self) -> String {
        if self.given {
            format!("--max-triangles {}", self.max)
        } else {
            match self.memory {
                Some(m) => format!(
                    "--max-triangles {} (the default: {:.1} GiB of physical memory at \
                     {BYTES_PER_TRIANGLE} bytes a triangle; give a larger --max-triangles to try)",
                    self.max,
                    m as f64 / (1u64 << 30) as f64
                ),
                None => format!("--max-triangles {} (the default, 32-bit triangle ids)", self.max),
            }
        }
    }
    /// A load's error about the cap, said in the CLI's terms.
    fn explain(&self, e: mlbvh::Error) -> mlbvh::Error {
        match e {
            mlbvh::Error::TriangleCap { path, what, max, .. } => {
                mlbvh::Error::TriangleCap { path, what, max, cap: self.describe() }
            }
            e => e,
        }
    }
}

pub enum Input {
    File(Scene),
    Synthetic(Soup),
}

impl Input {
    /// A scene file, or `synthetic:N[:SEED]`, within `cap` input triangles.
    pub fn load(path: &Path, cap: Cap) -> mlbvh::Result<Input> {
        if let Some((spec, rest)) = path.to_str().and_then(|s| Some((s, s.strip_prefix("synthetic:")?))) {
            // Refused before anything is generated: ids are 32-bit.
            let max = mlbvh::scene::MAX_TRIANGLE_IDS;
            let bad = |what: String| mlbvh::Error::InvalidOption {
                name: "scene",
                what: format!("{spec}: {what} (synthetic:N[:SEED], N in 1..={max}, SEED in 0..=2^64-1)"),
            };
            let parts: Vec<&str> = rest.split(':').collect();
            if parts.len() > 2 {
                return Err(bad("too many fields".into()));
            }
            let n: u64 = match parts[0].replace('_', "").parse::<u64>() {
                Ok(n) => n,
                Err(e) if *e.kind() == std::num::IntErrorKind::PosOverflow => u64::MAX,
                Err(_) => return Err(bad(format!("{:?} is not a number of triangles", parts[0]))),
            };
            if n > max {
                return Err(bad(format!("{} triangles is more than 32-bit triangle ids can name", parts[0])));
            }
            let seed: u64 = match parts.get(1) {
                Some(p) => p.replace('_', "").parse().map_err(|_| bad(format!("{p:?} is not a seed")))?,
                None => 1,
            };
            if n == 0 {
                return Err(mlbvh::Error::EmptyScene {
                    name: spec.into(),
                    input: 0,
                    non_finite: 0,
                    degenerate: 0,
                });
            }
            if n > cap.max {
                return Err(mlbvh::Error::InvalidOption {
                    name: "scene",
                    what: format!("{spec}: {n} triangles is more than {}", cap.describe()),
                });
            }
            return Ok(Input::Synthetic(Soup::new(n, seed)));
        }
        let options = mlbvh::scene::LoadOptions { max_triangles: cap.max, ..Default::default() };
        Ok(Input::File(Scene::load_with(path, &options).map_err(|e| cap.explain(e))?))
    }
    pub fn source(&self) -> &dyn TriangleSource {
        match self {
            Input::File(s) => s,
            Input::Synthetic(s) => s,
        }
    }
    pub fn dropped(&self) -> mlbvh::DropStats {
        match self {
            Input::File(s) => s.dropped(),
            Input::Synthetic(_) => Default::default(),
        }
    }
    /// Every file the load read (none for a synthetic scene): what an
    /// output may not replace.
    pub fn files(&self) -> &[PathBuf] {
        match self {
            Input::File(s) => s.files(),
            Input::Synthetic(_) => &[],
        }
    }
}
