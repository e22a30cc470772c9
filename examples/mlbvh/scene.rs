//! The scene a verb reads: a file, or a generated scene
//! (`synthetic:N[:SEED]`, `architecture:N[:SEED]`, `copies:K[:SEED]:PATH`),
//! within a triangle cap that memory sets unless `--max-triangles` does.

use mlbvh::scene::synthetic::{Architecture, Copies, Soup};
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
        let memory = mlbvh::builder::file::physical_memory();
        match given {
            Some(max) => Cap { max, given: true, memory },
            None => Cap {
                max: memory.map_or(ids, |m| (m / BYTES_PER_TRIANGLE).clamp(1, ids)),
                given: false,
                memory,
            },
        }
    }
    /// The id limit, for a scene streamed within a RAM budget (which
    /// memory does not cap).
    pub fn ids() -> Cap {
        Cap { max: mlbvh::scene::MAX_TRIANGLE_IDS, given: false, memory: None }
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
    /// A scene file parsed again on every pass (`build --ram-budget`).
    Streamed(mlbvh::scene::StreamedScene),
    Synthetic(Soup),
    Architecture(Architecture),
    /// Copies of a scene file, and that file's load.
    Copies(Copies, Scene),
}

/// The generated scene specs (not files): `synthetic:`, `architecture:`
/// and `copies:` (which names a file after its fields).
pub const GENERATED: [&str; 3] = ["synthetic:", "architecture:", "copies:"];

/// Whether `scene` is a generated scene spec rather than a file.
pub fn is_generated(scene: &str) -> bool {
    GENERATED.iter().any(|p| scene.starts_with(p))
}

/// A spec's number field (underscores allowed); past u64 reads as u64::MAX
/// so that the caller's range check names it.
fn number(field: &str) -> Option<u64> {
    match field.replace('_', "").parse::<u64>() {
        Ok(n) => Some(n),
        Err(e) if *e.kind() == std::num::IntErrorKind::PosOverflow => Some(u64::MAX),
        Err(_) => None,
    }
}

/// Whether `field` is a seed: digits (and underscores) only.
fn is_seed(field: &str) -> bool {
    !field.is_empty()
        && field.chars().all(|c| c.is_ascii_digit() || c == '_')
        && field.replace('_', "").parse::<u64>().is_ok()
}

impl Input {
    /// A scene file, `synthetic:N[:SEED]`, `architecture:N[:SEED]` or
    /// `copies:K[:SEED]:PATH`, within `cap` input triangles; a file
    /// `stream`ed (counted now, parsed on every pass) rather than loaded.
    pub fn load(path: &Path, cap: Cap, stream: bool) -> mlbvh::Result<Input> {
        let max = mlbvh::scene::MAX_TRIANGLE_IDS;
        if let Some(spec) = path.to_str() {
            for (prefix, form) in
                [("synthetic:", "synthetic:N[:SEED]"), ("architecture:", "architecture:N[:SEED]")]
            {
                let Some(rest) = spec.strip_prefix(prefix) else { continue };
                let (n, seed) = Self::count_and_seed(spec, rest, form, cap)?;
                return Ok(if prefix == "synthetic:" {
                    Input::Synthetic(Soup::new(n, seed))
                } else {
                    Input::Architecture(Architecture::new(n, seed))
                });
            }
            if let Some(rest) = spec.strip_prefix("copies:") {
                let bad = |what: String| mlbvh::Error::InvalidOption {
                    name: "scene",
                    what: format!(
                        "{spec}: {what} (copies:K[:SEED]:PATH, K copies in 1..=2^32-1, SEED in 0..=2^64-1)"
                    ),
                };
                let Some((k, rest)) = rest.split_once(':') else {
                    return Err(bad("no scene file named".into()));
                };
                let k = match number(k) {
                    Some(k @ 1..=0xFFFF_FFFF) => k as u32,
                    _ => return Err(bad(format!("{k:?} is not a number of copies"))),
                };
                // A second field of digits followed by more is the seed.
                let (seed, file) = match rest.split_once(':') {
                    Some((s, file)) if is_seed(s) => (s.replace('_', "").parse().expect("digits"), file),
                    _ => (1, rest),
                };
                if file.is_empty() {
                    return Err(bad("no scene file named".into()));
                }
                let options = mlbvh::scene::LoadOptions { max_triangles: cap.max, ..Default::default() };
                let base = Scene::load_with(file, &options).map_err(|e| cap.explain(e))?;
                let n = base.len_kept().saturating_mul(k as u64);
                if n > max {
                    return Err(bad(format!("{n} triangles is more than 32-bit triangle ids can name")));
                }
                if n > cap.max {
                    return Err(mlbvh::Error::InvalidOption {
                        name: "scene",
                        what: format!("{spec}: {n} triangles is more than {}", cap.describe()),
                    });
                }
                return Ok(Input::Copies(Copies::new(&base, k, seed)?, base));
            }
        }
        let options = mlbvh::scene::LoadOptions { max_triangles: cap.max, ..Default::default() };
        if stream {
            let s = mlbvh::scene::StreamedScene::open(path, &options).map_err(|e| cap.explain(e))?;
            return Ok(Input::Streamed(s));
        }
        Ok(Input::File(Scene::load_with(path, &options).map_err(|e| cap.explain(e))?))
    }

    /// N and SEED of `synthetic:N[:SEED]` or `architecture:N[:SEED]` (`form`),
    /// refused before anything is generated: ids are 32-bit.
    fn count_and_seed(spec: &str, rest: &str, form: &str, cap: Cap) -> mlbvh::Result<(u64, u64)> {
        let max = mlbvh::scene::MAX_TRIANGLE_IDS;
        let bad = |what: String| mlbvh::Error::InvalidOption {
            name: "scene",
            what: format!("{spec}: {what} ({form}, N in 1..={max}, SEED in 0..=2^64-1)"),
        };
        let parts: Vec<&str> = rest.split(':').collect();
        if parts.len() > 2 {
            return Err(bad("too many fields".into()));
        }
        let Some(n) = number(parts[0]) else {
            return Err(bad(format!("{:?} is not a number of triangles", parts[0])));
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
        Ok((n, seed))
    }

    pub fn source(&self) -> &dyn TriangleSource {
        match self {
            Input::File(s) => s,
            Input::Streamed(s) => s,
            Input::Synthetic(s) => s,
            Input::Architecture(s) => s,
            Input::Copies(s, _) => s,
        }
    }
    pub fn dropped(&self) -> mlbvh::DropStats {
        match self {
            Input::File(s) => s.dropped(),
            Input::Streamed(s) => s.dropped(),
            Input::Synthetic(_) | Input::Architecture(_) => Default::default(),
            Input::Copies(c, _) => c.dropped(),
        }
    }
    /// Every file the load read (none for a generated scene; the base
    /// file for copies): what an output may not replace.
    pub fn files(&self) -> &[PathBuf] {
        match self {
            Input::File(s) | Input::Copies(_, s) => s.files(),
            Input::Streamed(s) => s.files(),
            Input::Synthetic(_) | Input::Architecture(_) => &[],
        }
    }
}
