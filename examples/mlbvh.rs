//! The mlbvh command line.
//!
//! ```text
//! cargo run --release --example mlbvh -- blocks SCENE [--gpu-budget 64MiB] [--backend auto|gpu|cpu] [--json]
//! ```
//!
//! SCENE is an `.obj`, `.gltf`, `.glb` or `.ply` file (optionally `.gz`),
//! or `synthetic:N[:SEED]` for a generated scene of N triangles.
//! Human-readable output goes to stderr; `--json` prints one JSON object as
//! the last line of stdout. Any error exits non-zero with one line.

use clap::{CommandFactory, Parser, Subcommand};
use mlbvh::builder::{BlockOptions, block_scene_with};
use mlbvh::scene::synthetic::Soup;
use mlbvh::{Backend, Device, Progress};
use mlbvh::{GpuOptions, Scene, TriangleSource};
use serde_json::json;
use std::cell::Cell;
use std::io::IsTerminal;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

#[derive(Parser)]
#[command(name = "mlbvh", version, about = "Out-of-core multi-level BVH builder")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Sort a scene along the Morton curve and cut it into GPU-sized blocks.
    Blocks {
        /// Scene file (.obj, .gltf, .glb, .ply, optionally .gz) or synthetic:N[:SEED].
        scene: String,
        /// GPU memory budget, e.g. 16MiB, 1GiB, or bytes.
        #[arg(long, default_value = "256MiB", value_parser = parse_budget)]
        gpu_budget: u64,
        /// Where the stages run.
        #[arg(long, default_value = "auto")]
        backend: Backend,
        /// Most input triangles the scene may have (default: what physical
        /// memory holds through a build, at 128 bytes a triangle).
        #[arg(long, value_parser = parse_max_triangles)]
        max_triangles: Option<u64>,
        /// Print one JSON object as the last line of stdout.
        #[arg(long)]
        json: bool,
    },
    /// Build a scene into a .mlbvh file.
    Build {
        /// Scene file (.obj, .gltf, .glb, .ply, optionally .gz) or synthetic:N[:SEED].
        scene: String,
        /// Output file.
        #[arg(short, long)]
        output: std::path::PathBuf,
        /// GPU memory budget each block's build must fit, e.g. 16MiB.
        #[arg(long, default_value = "256MiB", value_parser = parse_budget)]
        gpu_budget: u64,
        /// Most triangle references per leaf (1..=255).
        #[arg(long, default_value_t = 4, value_parser = clap::value_parser!(u32).range(1..=255))]
        leaf_size: u32,
        /// Where the stages run.
        #[arg(long, default_value = "auto")]
        backend: Backend,
        /// Most input triangles the scene may have (default: what physical
        /// memory holds through a build, at 128 bytes a triangle).
        #[arg(long, value_parser = parse_max_triangles)]
        max_triangles: Option<u64>,
        #[arg(long)]
        json: bool,
    },
    /// Print a .mlbvh file's header, block table summary, SAH and depths.
    Info {
        file: std::path::PathBuf,
        #[arg(long)]
        json: bool,
    },
    /// Trace rays through a .mlbvh file (two-phase traversal) into a hit file.
    Trace {
        file: std::path::PathBuf,
        /// Ray file: 32 bytes a ray, ox oy oz tmin dx dy dz tmax as f32.
        #[arg(long, conflicts_with = "random")]
        rays: Option<std::path::PathBuf>,
        /// N random rays: origin uniform in the scene box, direction uniform on the sphere.
        #[arg(long)]
        random: Option<usize>,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Hit file: 16 bytes a ray, t tri u v.
        #[arg(short, long)]
        output: std::path::PathBuf,
        /// Any hit (occlusion) instead of closest hit.
        #[arg(long)]
        any: bool,
        /// RAM for cached blocks.
        #[arg(long, default_value = "1GiB", value_parser = parse_size)]
        ram_budget: u64,
        /// GPU memory for everything the tracer holds: rays, records, hits
        /// and the blocks it keeps.
        #[arg(long, default_value = "256MiB", value_parser = parse_budget)]
        gpu_budget: u64,
        /// Most GPU memory for blocks kept between beams (default: as much
        /// as the GPU budget leaves).
        #[arg(long, value_parser = parse_size)]
        gpu_cache: Option<u64>,
        /// Rays traced together (smaller where the GPU budget needs it),
        /// 1..=16777216; rays are read or made, and hits written, a batch
        /// at a time.
        #[arg(long, default_value_t = 1 << 20)]
        batch: usize,
        /// Where the tracer runs.
        #[arg(long, default_value = "auto")]
        backend: Backend,
        #[arg(long)]
        json: bool,
    },
    /// Render a picture through the tracer: primary rays, then normal,
    /// depth or ambient-occlusion shading (AO by any-hit rays). A scene
    /// file is first built into STEM.mlbvh beside the image (refused if
    /// that exists: render it, or give --mlbvh), or into --mlbvh PATH.
    Render {
        /// A .mlbvh file, or a scene to build first (a file, or
        /// synthetic:N[:SEED]).
        input: std::path::PathBuf,
        /// Output image: .png (8-bit sRGB) or .exr (linear depth or AO).
        #[arg(short, long)]
        output: std::path::PathBuf,
        /// Where to build a scene input (replaced if it exists).
        #[arg(long)]
        mlbvh: Option<std::path::PathBuf>,
        #[arg(long, default_value_t = 640)]
        width: u32,
        #[arg(long, default_value_t = 480)]
        height: u32,
        /// "auto" frames the scene box; or eye=x,y,z,at=x,y,z,fov=deg.
        #[arg(long, default_value = "auto")]
        camera: String,
        #[arg(long, default_value = "ao")]
        shade: Shade,
        /// Any-hit rays a shaded pixel, 1..=4096 (past 4096 more samples
        /// change a pixel by under two 8-bit steps; they are only time).
        #[arg(long, default_value_t = 8, value_parser = clap::value_parser!(u32).range(1..=MAX_AO_SAMPLES as i64))]
        ao_samples: u32,
        #[arg(long, default_value = "256MiB", value_parser = parse_budget)]
        gpu_budget: u64,
        #[arg(long, default_value = "1GiB", value_parser = parse_size)]
        ram_budget: u64,
        #[arg(long, default_value = "auto")]
        backend: Backend,
        /// Most input triangles a scene input may have (default: what
        /// physical memory holds through a build, at 128 bytes a triangle).
        #[arg(long, value_parser = parse_max_triangles)]
        max_triangles: Option<u64>,
        #[arg(long)]
        json: bool,
    },
    /// Check every checksum and every field of a .mlbvh file against the
    /// others (docs/FORMAT.md lists the checks).
    Verify {
        file: std::path::PathBuf,
        #[arg(long)]
        json: bool,
    },
}

#[derive(Clone, Copy, Debug, PartialEq, clap::ValueEnum)]
enum Shade {
    Normal,
    Depth,
    Ao,
}

struct Camera {
    eye: glam::Vec3,
    at: glam::Vec3,
    fov: f32,
}

fn parse_camera(s: &str, lo: glam::Vec3, hi: glam::Vec3) -> mlbvh::Result<Camera> {
    let c = (lo + hi) * 0.5;
    let r = ((hi - lo).length() * 0.5).max(1e-6);
    if s == "auto" {
        return Ok(Camera { eye: mlbvh::trace::framing_eye(lo, hi), at: c, fov: 45.0 });
    }
    let bad = || mlbvh::Error::InvalidOption {
        name: "camera",
        what: format!("{s:?} is not auto or eye=x,y,z,at=x,y,z,fov=deg"),
    };
    let mut cam = Camera { eye: c + glam::Vec3::Z * r * 2.4, at: c, fov: 45.0 };
    let mut rest = s;
    while !rest.is_empty() {
        let (key, tail) = rest.split_once('=').ok_or_else(bad)?;
        let n = if key == "fov" { 1 } else { 3 };
        let parts: Vec<&str> = tail.splitn(n + 1, ',').collect();
        if parts.len() < n {
            return Err(bad());
        }
        let nums: Vec<f32> = parts[..n]
            .iter()
            .map(|p| p.trim().parse::<f32>())
            .collect::<Result<_, _>>()
            .map_err(|_| bad())?;
        match key.trim() {
            "eye" => cam.eye = glam::Vec3::from_slice(&nums),
            "at" => cam.at = glam::Vec3::from_slice(&nums),
            "fov" => cam.fov = nums[0],
            _ => return Err(bad()),
        }
        rest = parts.get(n).copied().unwrap_or("");
    }
    // A view direction that normalises: not NaN, not too short to.
    let fw = (cam.at - cam.eye).normalize_or_zero();
    if !(cam.fov > 0.0 && cam.fov < 180.0)
        || !cam.eye.is_finite()
        || !cam.at.is_finite()
        || fw == glam::Vec3::ZERO
    {
        return Err(bad());
    }
    Ok(cam)
}

/// A byte size: a number (decimals allowed) and an optional binary unit.
/// Past 2^64 bytes is an error, not a saturated value.
fn parse_size(s: &str) -> Result<u64, String> {
    let t = s.trim();
    let split = t.find(|c: char| !c.is_ascii_digit() && c != '.').unwrap_or(t.len());
    let (num, unit) = t.split_at(split);
    let bad = || format!("{s:?} is not a size like 64MiB");
    let past = || format!("{s:?} is more than 2^64 bytes");
    let mul: u64 = match unit.trim().to_ascii_lowercase().as_str() {
        "" | "b" => 1,
        "k" | "kib" | "kb" => 1 << 10,
        "m" | "mib" | "mb" => 1 << 20,
        "g" | "gib" | "gb" => 1 << 30,
        "t" | "tib" | "tb" => 1 << 40,
        u => return Err(format!("unknown size unit {u:?} (use B, KiB, MiB, GiB, TiB)")),
    };
    let bytes: u128 = if num.contains('.') {
        let v: f64 = num.parse().map_err(|_| bad())?;
        let b = v * mul as f64;
        // 2^64 as f64: anything at or past it does not fit.
        if !(b < 18_446_744_073_709_551_616.0) {
            return Err(past());
        }
        b as u128
    } else {
        let v: u128 = num.parse().map_err(|e: std::num::ParseIntError| {
            if *e.kind() == std::num::IntErrorKind::PosOverflow { past() } else { bad() }
        })?;
        v.checked_mul(mul as u128).ok_or_else(past)?
    };
    u64::try_from(bytes).map_err(|_| past())
}

/// A GPU budget: a size, at least the build's minimum.
fn parse_budget(s: &str) -> Result<u64, String> {
    let b = parse_size(s)?;
    let min = mlbvh::MIN_BUDGET_BYTES;
    if b < min {
        return Err(format!("{b} bytes is below the minimum of {} MiB", min >> 20));
    }
    Ok(b)
}

/// Bytes of memory one input triangle takes through a whole build, for
/// the default of `--max-triangles`: the scene holds 40, and the build
/// about 55 more (`/usr/bin/time -v` on `build --backend cpu`: a 2M
/// triangle grid PLY at 408 MB peak, 4M at 596 MB, 8M at 948 MB, so about
/// 90 bytes a triangle over some 200 MB of fixed cost; `synthetic:N`,
/// which holds no scene, at 318 MB for 2M and 631 MB for 8M, 53 bytes a
/// triangle). 128 leaves room for the rest (GPU staging, the page cache).
const BYTES_PER_TRIANGLE: u64 = 128;

/// A `--max-triangles` value: 1..=2^32-1.
fn parse_max_triangles(s: &str) -> Result<u64, String> {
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
struct Cap {
    max: u64,
    given: bool,
    /// Physical memory, where known: what a default cap came from.
    memory: Option<u64>,
}

impl Cap {
    fn new(given: Option<u64>) -> Cap {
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
                    "--max-triangles {} (the default: {:.1} GiB of physical memory at {BYTES_PER_TRIANGLE} bytes a triangle; give a larger --max-triangles to try)",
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
            mlbvh::Error::Mesh { path, what } if what.contains("max_triangles") => {
                let what = match what.find("the load's max_triangles") {
                    Some(_) => what.replace("the load's max_triangles", &self.describe()),
                    None => format!("{what} ({})", self.describe()),
                };
                mlbvh::Error::Mesh { path, what }
            }
            e => e,
        }
    }
}

enum Input {
    File(Scene),
    Synthetic(Soup),
}

impl Input {
    /// A scene file, or `synthetic:N[:SEED]`, within `cap` input triangles.
    fn load(path: &Path, cap: Cap) -> mlbvh::Result<Input> {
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
    fn source(&self) -> &dyn TriangleSource {
        match self {
            Input::File(s) => s,
            Input::Synthetic(s) => s,
        }
    }
    fn dropped(&self) -> mlbvh::DropStats {
        match self {
            Input::File(s) => s.dropped(),
            Input::Synthetic(_) => Default::default(),
        }
    }
    /// Every file the load read (none for a synthetic scene): what an
    /// output may not replace.
    fn files(&self) -> &[PathBuf] {
        match self {
            Input::File(s) => s.files(),
            Input::Synthetic(_) => &[],
        }
    }
}

fn mib(b: u64) -> String {
    format!("{:.1} MiB", b as f64 / (1u64 << 20) as f64)
}

/// Most rays a trace batch may hold (512 MiB of rays, 256 MiB of hits).
const MAX_BATCH: usize = 1 << 24;
/// Most pixels a render may have: it holds about 80 bytes a pixel.
const MAX_PIXELS: u64 = 1 << 24;
/// Rays traced at once by render (primary and AO), for bounded memory.
const RENDER_BATCH: usize = 1 << 20;
/// Most `--ao-samples`: at 4096 a pixel's AO estimate has a standard
/// error of at most 0.5/sqrt(4096) = 0.008 (two 8-bit steps at worst),
/// past which more samples are only time; and a picture of the most
/// pixels (2^24) at 4096 is already 2^36 rays.
const MAX_AO_SAMPLES: u32 = 4096;

/// Refuses an output (given as `option`) that is one of `inputs`: writing
/// it would replace the input.
fn refuse_input(output: &Path, option: &str, inputs: &[PathBuf]) -> mlbvh::Result<()> {
    if let Some(i) = inputs.iter().find(|i| mlbvh::format::same_file(output, i)) {
        return Err(mlbvh::Error::Output {
            path: output.to_path_buf(),
            what: format!(
                "{option} names the input {} (writing it would replace that); name another file",
                i.display()
            ),
        });
    }
    // Writing the output removes leftover temporaries of its name.
    if let Some(i) = inputs.iter().find(|i| mlbvh::format::is_temporary_of(i, output)) {
        return Err(mlbvh::Error::Output {
            path: i.clone(),
            what: format!(
                "is named like a leftover temporary of {option} {}, which writing it removes; rename it",
                output.display()
            ),
        });
    }
    Ok(())
}

/// Bytes free to this user on the file system that holds `path`'s folder;
/// unknown where it reports no size at all (0 blocks: tmpfs `size=0`,
/// some FUSE file systems).
#[cfg(unix)]
fn free_bytes(path: &Path) -> Option<u64> {
    use std::os::unix::ffi::OsStrExt;
    let dir = path.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let c = std::ffi::CString::new(dir.as_os_str().as_bytes()).ok()?;
    let mut st: libc::statvfs = unsafe { std::mem::zeroed() };
    // SAFETY: a NUL-terminated path and a statvfs to fill.
    if unsafe { libc::statvfs(c.as_ptr(), &mut st) } != 0 || st.f_blocks == 0 {
        return None;
    }
    Some((st.f_bavail as u64).saturating_mul(st.f_frsize as u64))
}

#[cfg(not(unix))]
fn free_bytes(_: &Path) -> Option<u64> {
    None
}

/// One notice line for each stale temporary a write removed.
fn notice_removed(paths: &[PathBuf]) {
    for p in paths {
        eprintln!("notice: removed stale temporary {}", p.display());
    }
}

/// Progress over several trace calls: each call's rays counted on from
/// the ones before, out of the whole.
struct Overall<'a> {
    bar: &'a Bar,
    before: Cell<u64>,
    total: Cell<u64>,
}

impl Progress for Overall<'_> {
    fn update(&self, stage: &'static str, done: u64, _total: u64) {
        let done = self.before.get() + done;
        self.bar.update(stage, done, self.total.get().max(done));
    }
}

fn run(cli: Cli) -> mlbvh::Result<()> {
    match cli.command {
        Command::Blocks { scene, gpu_budget, backend, max_triangles, json } => {
            let t = Instant::now();
            let input = Input::load(Path::new(&scene), Cap::new(max_triangles))?;
            let load = t.elapsed().as_secs_f64();
            let src = input.source();
            let dropped = input.dropped();
            eprintln!(
                "loaded {scene}: {} triangles ({} dropped: {} non-finite, {} degenerate) in {load:.2} s",
                src.len(),
                dropped.total(),
                dropped.non_finite,
                dropped.degenerate
            );
            let options = BlockOptions::default();
            let (device, notice) = Device::open(
                backend,
                GpuOptions { budget_bytes: gpu_budget, max_binding_bytes: None, ..Default::default() },
            )?;
            if let Some(n) = notice {
                eprintln!("notice: {n}");
            }
            eprintln!("backend {} on {}", device.name(), device.adapter());
            let bar = Bar::new();
            let r = block_scene_with(&device, src, &options, &bar)?;
            bar.clear();
            let sizes: Vec<u64> = r.blocks().iter().map(|b| b.len).collect();
            let (min, max) =
                (sizes.iter().copied().min().unwrap_or(0), sizes.iter().copied().max().unwrap_or(0));
            let mean =
                if sizes.is_empty() { 0.0 } else { sizes.iter().sum::<u64>() as f64 / sizes.len() as f64 };
            let max_block_bytes =
                if sizes.is_empty() { 0 } else { options.working_set.bytes(max, gpu_budget) };
            let s = r.seconds;
            let digest = format!("{:016x}", r.digest());
            eprintln!(
                "{} blocks at level {} ({} cells before merging, {} forced splits); triangles per block {min}..{max}, mean {mean:.0}",
                sizes.len(),
                r.blocking.level,
                r.blocking.blocks_at_level,
                r.blocking.forced_splits
            );
            eprintln!(
                "largest block working set {} of budget {}; peak GPU {}; {} sort segment(s)",
                mib(max_block_bytes),
                mib(gpu_budget),
                mib(r.peak_gpu_bytes),
                r.segments
            );
            eprintln!(
                "seconds: load {load:.3}, bounds {:.3}, morton {:.3}, sort {:.3}, blocking {:.3}",
                s.bounds, s.morton, s.sort, s.blocking
            );
            eprintln!("digest {digest}");
            if json {
                let v = json!({
                    "scene": scene,
                    "triangles": src.len(),
                    "dropped": { "non_finite": dropped.non_finite, "degenerate": dropped.degenerate, "skipped_faces": dropped.skipped_faces },
                    "blocks": sizes.len(),
                    "level": r.blocking.level,
                    "blocks_at_level": r.blocking.blocks_at_level,
                    "forced_splits": r.blocking.forced_splits,
                    "block_triangles": { "min": min, "max": max, "mean": mean },
                    "max_block_bytes": max_block_bytes,
                    "budget_bytes": gpu_budget,
                    "peak_gpu_bytes": r.peak_gpu_bytes,
                    "sort_segments": r.segments,
                    "backend": device.name(),
                    "adapter": device.adapter(),
                    "bounds": { "min": r.bounds.min.to_array(), "max": r.bounds.max.to_array() },
                    "seconds": { "load": load, "bounds": s.bounds, "morton": s.morton, "sort": s.sort, "blocking": s.blocking },
                    "digest": digest,
                });
                println!("{v}");
            }
            Ok(())
        }
        Command::Build { scene, output, gpu_budget, leaf_size, backend, max_triangles, json } => {
            mlbvh::format::check_output(&output)?;
            // Before any work, the file the user named; after the load
            // (nothing is written before it), every file the load read,
            // such as a glTF's buffers, as the loader resolved them.
            if !scene.starts_with("synthetic:") {
                refuse_input(&output, "-o", &[PathBuf::from(&scene)])?;
            }
            let t = Instant::now();
            let input = Input::load(Path::new(&scene), Cap::new(max_triangles))?;
            refuse_input(&output, "-o", input.files())?;
            let load = t.elapsed().as_secs_f64();
            let src = input.source();
            let dropped = input.dropped();
            eprintln!("loaded {scene}: {} triangles ({} dropped) in {load:.2} s", src.len(), dropped.total());
            let (device, notice) =
                Device::open(backend, GpuOptions { budget_bytes: gpu_budget, ..Default::default() })?;
            if let Some(n) = notice {
                eprintln!("notice: {n}");
            }
            eprintln!("backend {} on {}", device.name(), device.adapter());
            let options = mlbvh::builder::file::BuildOptions {
                sbvh: mlbvh::builder::sbvh::SbvhOptions { max_leaf: leaf_size, ..Default::default() },
                ..Default::default()
            };
            notice_removed(&mlbvh::format::remove_stale_temporaries(&output));
            let bar = Bar::new();
            let r = mlbvh::builder::file::build_file(&device, src, &options, &output, &bar)?;
            bar.clear();
            let s = r.seconds;
            eprintln!(
                "{}: {} triangles in {} blocks, {} references ({:.3}x), {} nodes, SAH {:.2}, {}",
                output.display(),
                r.triangles,
                r.blocks,
                r.references,
                r.references as f64 / r.triangles as f64,
                r.nodes,
                r.sah,
                mib(r.file_bytes)
            );
            let saved = (s.sbvh + s.write - s.build_write).max(0.0);
            eprintln!(
                "seconds: load {load:.2}, blocking {:.2}, distribute {:.2}, sbvh {:.2}, write {:.2} (on its own thread: sbvh+write took {:.2} wall, {saved:.2} s hidden), top {:.3}, total {:.2}",
                s.bounds + s.morton + s.sort + s.blocking,
                s.distribute,
                s.sbvh,
                s.write,
                s.build_write,
                s.top,
                s.total
            );
            if json {
                println!(
                    "{}",
                    json!({
                        "scene": scene,
                        "output": output,
                        "triangles": r.triangles,
                        "dropped": { "non_finite": dropped.non_finite, "degenerate": dropped.degenerate, "skipped_faces": dropped.skipped_faces },
                        "blocks": r.blocks,
                        "references": r.references,
                        "nodes": r.nodes,
                        "sah": r.sah,
                        "file_bytes": r.file_bytes,
                        "peak_gpu_bytes": r.peak_gpu_bytes,
                        "budget_bytes": gpu_budget,
                        "backend": device.name(),
                        "adapter": device.adapter(),
                        "seconds": { "load": load, "bounds": s.bounds, "morton": s.morton, "sort": s.sort, "blocking": s.blocking,
                                     "distribute": s.distribute, "sbvh": s.sbvh, "write": s.write, "sbvh_and_write_wall": s.build_write,
                                     "top": s.top, "total": s.total + load },
                        "write_overlap_seconds": (s.sbvh + s.write - s.build_write).max(0.0),
                    })
                );
            }
            Ok(())
        }
        Command::Info { file, json } => {
            let f = mlbvh::format::MlbvhFile::open(&file)?;
            // open() accepts a cut file (a tracer can name the missing
            // block); info refuses it rather than describe what is not there.
            f.check_complete()?;
            let h = *f.header();
            let b = f.blocks();
            let tri: Vec<u32> = b.iter().map(|e| e.triangles).collect();
            let bytes: Vec<u64> = b.iter().map(|e| e.length).collect();
            let (tmin, tmax) =
                (tri.iter().min().copied().unwrap_or(0), tri.iter().max().copied().unwrap_or(0));
            let (bmin, bmax) =
                (bytes.iter().min().copied().unwrap_or(0), bytes.iter().max().copied().unwrap_or(0));
            let top_depth = mlbvh::bvh::depth(f.top());
            let depths: Vec<u32> = b.iter().map(|e| e.depth).collect();
            let (dmin, dmax) =
                (depths.iter().min().copied().unwrap_or(0), depths.iter().max().copied().unwrap_or(0));
            let dmean = depths.iter().map(|&d| d as f64).sum::<f64>() / depths.len().max(1) as f64;
            eprintln!("{}: mlbvh version {}, {} bytes", file.display(), h.version, h.file_len);
            eprintln!(
                "{} triangles ({} input), {} references, {} blocks, {} top-level nodes (depth {top_depth})",
                h.triangles, h.input_triangles, h.references, h.blocks, h.top_nodes
            );
            eprintln!(
                "block triangles {tmin}..{tmax}, block sections {}..{}, block depths {dmin}..{dmax} (mean {dmean:.1})",
                mib(bmin),
                mib(bmax)
            );
            eprintln!(
                "scene {:?} .. {:?}; SAH {:.2}; leaf size {}, split budget {}, built for a {} GPU budget",
                h.scene_min,
                h.scene_max,
                h.sah,
                h.leaf_size,
                h.split_budget,
                mib(h.gpu_budget)
            );
            if json {
                println!(
                    "{}",
                    json!({
                        "version": h.version, "file_bytes": h.file_len, "triangles": h.triangles, "input_triangles": h.input_triangles,
                        "references": h.references, "blocks": h.blocks, "top_nodes": h.top_nodes, "top_depth": top_depth,
                        "block_triangles": { "min": tmin, "max": tmax }, "block_bytes": { "min": bmin, "max": bmax },
                        "block_depth": { "min": dmin, "max": dmax, "mean": dmean }, "max_depth": top_depth as u64 + dmax as u64,
                        "scene": { "min": h.scene_min, "max": h.scene_max }, "sah": h.sah, "leaf_size": h.leaf_size,
                        "split_budget": h.split_budget, "gpu_budget": h.gpu_budget,
                    })
                );
            }
            Ok(())
        }
        Command::Trace {
            file,
            rays,
            random,
            seed,
            output,
            any,
            ram_budget,
            gpu_budget,
            gpu_cache,
            batch,
            backend,
            json,
        } => {
            if !(1..=MAX_BATCH).contains(&batch) {
                return Err(mlbvh::Error::InvalidOption {
                    name: "batch",
                    what: format!("{batch} rays is not in 1..={MAX_BATCH}"),
                });
            }
            let mut inputs = vec![file.clone()];
            inputs.extend(rays.clone());
            refuse_input(&output, "-o", &inputs)?;
            let f = mlbvh::format::MlbvhFile::open(&file)?;
            f.check_complete()?;
            let h = *f.header();
            // Rays come a batch at a time, from the file or the generator
            // (whose sequence does not depend on the batching).
            enum Source {
                File(mlbvh::trace::RayReader),
                Random(mlbvh::trace::RandomRays, u64),
            }
            let mut source = match (rays, random) {
                (Some(p), None) => Source::File(mlbvh::trace::RayReader::open(&p)?),
                (None, Some(n)) => Source::Random(
                    mlbvh::trace::RandomRays::new(
                        glam::Vec3::from_array(h.scene_min),
                        glam::Vec3::from_array(h.scene_max),
                        seed,
                    ),
                    n as u64,
                ),
                _ => {
                    return Err(mlbvh::Error::InvalidOption {
                        name: "rays",
                        what: "give --rays FILE or --random N".into(),
                    });
                }
            };
            let total = match &source {
                Source::File(r) => r.rays().unwrap_or(0),
                Source::Random(_, n) => *n,
            };
            let query = if any { mlbvh::trace::Query::Any } else { mlbvh::trace::Query::Closest };
            // Refused up front rather than after hours of tracing.
            let need = total.saturating_mul(16);
            if let Some(free) = free_bytes(&output).filter(|&f| f < need) {
                return Err(mlbvh::Error::Output {
                    path: output.clone(),
                    what: format!("{total} hits need {need} bytes, and its file system has {free} free"),
                });
            }
            // Opened first: an unwritable output fails before any work.
            let out = mlbvh::format::AtomicFile::create(&output)?;
            notice_removed(out.removed_stale());
            let mut out = std::io::BufWriter::with_capacity(1 << 20, out);
            let (device, notice) =
                Device::open(backend, GpuOptions { budget_bytes: gpu_budget, ..Default::default() })?;
            if let Some(n) = notice {
                eprintln!("notice: {n}");
            }
            let options =
                mlbvh::trace::TraceOptions { ram_budget, batch, gpu_cache: gpu_cache.unwrap_or(u64::MAX) };
            let t = Instant::now();
            let bar = Bar::new();
            let overall = Overall { bar: &bar, before: Cell::new(0), total: Cell::new(total) };
            let mut tracer = mlbvh::trace::Tracer::new(&f, &device, options)?.with_progress(&overall);
            // Tracing time only: not reading, generating or writing.
            let mut secs = t.elapsed().as_secs_f64();
            let mut st = mlbvh::trace::TraceStats::default();
            let mut chunk = Vec::with_capacity(batch.min(total.max(1) as usize));
            loop {
                chunk.clear();
                match &mut source {
                    Source::File(r) => {
                        r.read(batch, &mut chunk)?;
                    }
                    Source::Random(g, left) => {
                        let n = (*left).min(batch as u64) as usize;
                        chunk.extend(g.by_ref().take(n));
                        *left -= n as u64;
                    }
                }
                if chunk.is_empty() {
                    break;
                }
                let t = Instant::now();
                let (hits, s) = tracer.trace(&chunk, query)?;
                secs += t.elapsed().as_secs_f64();
                st.add(&s);
                overall.before.set(overall.before.get() + chunk.len() as u64);
                out.write_all(bytemuck::cast_slice::<mlbvh::trace::Hit, u8>(&hits))
                    .map_err(|e| mlbvh::Error::Io { path: output.clone(), source: e })?;
            }
            bar.clear();
            out.into_inner()
                .map_err(|e| mlbvh::Error::Io { path: output.clone(), source: e.into_error() })?
                .commit()?;
            let mrays = st.rays as f64 / secs / 1e6;
            eprintln!(
                "{}: {} rays, {} hits ({} invalid rays counted as misses), {mrays:.2} Mrays/s on {}; {} records, {} skipped; {} batches, {} beams, {} block reads ({}), {} uploads ({}); top {:.2} s, cluster {:.2} s, blocks {:.2} s, I/O wait {:.2} s (of {:.2} s reading)",
                file.display(),
                st.rays,
                st.hits,
                st.invalid_rays,
                device.adapter(),
                st.records,
                st.records_skipped,
                st.batches,
                st.beams,
                st.block_reads,
                mib(st.bytes_read),
                st.block_uploads,
                mib(st.bytes_uploaded),
                st.seconds_top,
                st.seconds_cluster,
                st.seconds_blocks,
                st.seconds_io_wait,
                st.seconds_read
            );
            if json {
                println!(
                    "{}",
                    json!({
                        "rays": st.rays, "hits": st.hits, "invalid_rays": st.invalid_rays, "mrays_per_s": mrays,
                        "records": st.records, "records_skipped": st.records_skipped,
                        "beams": st.beams, "resident_beams": st.resident_beams, "blocks": h.blocks, "file_bytes": h.file_len,
                        "block_uploads": st.block_uploads, "gpu_evictions": st.gpu_evictions, "block_reads": st.block_reads, "bytes_read": st.bytes_read, "bytes_uploaded": st.bytes_uploaded,
                        "batches": st.batches, "batch_retries": st.batch_retries, "peak_gpu_bytes": st.peak_gpu_bytes, "peak_ram_bytes": st.peak_ram_bytes,
                        "budget_bytes": gpu_budget, "ram_budget_bytes": ram_budget, "backend": device.name(), "adapter": device.adapter(),
                        "seconds": { "top": st.seconds_top, "cluster": st.seconds_cluster, "blocks": st.seconds_blocks, "io_wait": st.seconds_io_wait, "read": st.seconds_read, "total": secs },
                    })
                );
            }
            Ok(())
        }
        Command::Render {
            input,
            output,
            mlbvh: built,
            width,
            height,
            camera,
            shade,
            ao_samples,
            gpu_budget,
            ram_budget,
            backend,
            max_triangles,
            json,
        } => {
            let ext =
                output.extension().map(|e| e.to_string_lossy().to_ascii_lowercase()).unwrap_or_default();
            if ext != "png" && ext != "exr" {
                return Err(mlbvh::Error::InvalidOption {
                    name: "output",
                    what: format!("{} is not a .png or .exr path", output.display()),
                });
            }
            if width == 0 || height == 0 {
                return Err(mlbvh::Error::InvalidOption {
                    name: "width/height",
                    what: format!("{width}x{height}: --width and --height must be at least 1"),
                });
            }
            if width as u64 * height as u64 > MAX_PIXELS {
                return Err(mlbvh::Error::InvalidOption {
                    name: "width/height",
                    what: format!(
                        "{width}x{height} is {} pixels, more than the {MAX_PIXELS} (4096x4096) a render holds in memory",
                        width as u64 * height as u64
                    ),
                });
            }
            // The camera's syntax, before any work (the box comes later).
            parse_camera(&camera, glam::Vec3::ZERO, glam::Vec3::ONE)?;
            let is_mlbvh = input.extension().is_some_and(|e| e == "mlbvh");
            let synthetic = !is_mlbvh && input.to_str().is_some_and(|s| s.starts_with("synthetic:"));
            // Before any work, the file the user named; a scene's other
            // files (a glTF's buffers) after its load, before any output
            // is committed.
            let inputs = if synthetic { vec![] } else { vec![input.clone()] };
            refuse_input(&output, "-o", &inputs)?;
            // Where a scene input is built: a path the user named, or
            // STEM.mlbvh beside the picture, which must not exist (it is
            // no file the user named to be replaced).
            let build_to = match (is_mlbvh, built) {
                (true, Some(_)) => {
                    return Err(mlbvh::Error::InvalidOption {
                        name: "mlbvh",
                        what: "--mlbvh names where to build a scene; the input is a .mlbvh file already"
                            .into(),
                    });
                }
                (true, None) => None,
                (false, Some(p)) => Some(p),
                (false, None) => {
                    // synthetic:N[:SEED] builds into synthetic-N[-SEED].mlbvh.
                    let stem = if synthetic {
                        input.to_string_lossy().replace(':', "-")
                    } else {
                        input
                            .file_name()
                            .map(|n| n.to_string_lossy().split('.').next().unwrap_or("").to_string())
                            .filter(|s| !s.is_empty())
                            .unwrap_or_else(|| "scene".into())
                    };
                    let p = output.with_file_name(format!("{stem}.mlbvh"));
                    if std::fs::symlink_metadata(&p).is_ok() {
                        return Err(mlbvh::Error::Output {
                            path: p.clone(),
                            what: format!(
                                "exists and render would build {} into it: render it (mlbvh render {} -o {}), build elsewhere with --mlbvh PATH, or remove it",
                                input.display(),
                                p.display(),
                                output.display()
                            ),
                        });
                    }
                    Some(p)
                }
            };
            if let Some(p) = &build_to {
                mlbvh::format::check_output(p)?;
                refuse_input(p, "--mlbvh", &inputs)?;
                if mlbvh::format::same_file(p, &output) {
                    return Err(mlbvh::Error::Output {
                        path: p.clone(),
                        what: "--mlbvh and -o name the same file; name two".into(),
                    });
                }
            }
            // Opened first: an unwritable output fails before any work.
            let image_file = mlbvh::format::AtomicFile::create(&output)?;
            notice_removed(image_file.removed_stale());
            let (device, notice) =
                Device::open(backend, GpuOptions { budget_bytes: gpu_budget, ..Default::default() })?;
            if let Some(n) = notice {
                eprintln!("notice: {n}");
            }
            let t0 = Instant::now();
            let file_path = match build_to {
                None => input.clone(),
                Some(out) => {
                    let scene = Input::load(&input, Cap::new(max_triangles))?;
                    // Neither output may be a file the load read.
                    refuse_input(&output, "-o", scene.files())?;
                    refuse_input(&out, "--mlbvh", scene.files())?;
                    let options = mlbvh::builder::file::BuildOptions::default();
                    notice_removed(&mlbvh::format::remove_stale_temporaries(&out));
                    let r = mlbvh::builder::file::build_file(
                        &device,
                        scene.source(),
                        &options,
                        &out,
                        &Bar::new(),
                    )?;
                    eprintln!(
                        "built {}: {} triangles in {} blocks, SAH {:.2}, {:.2} s",
                        out.display(),
                        r.triangles,
                        r.blocks,
                        r.sah,
                        r.seconds.total
                    );
                    out
                }
            };
            let f = mlbvh::format::MlbvhFile::open(&file_path)?;
            f.check_complete()?;
            let (lo, hi) =
                (glam::Vec3::from_array(f.header().scene_min), glam::Vec3::from_array(f.header().scene_max));
            let cam = parse_camera(&camera, lo, hi)?;
            let (w, h) = (width as usize, height as usize);
            let rays = mlbvh::trace::pinhole_rays(w, h, cam.eye, cam.at, cam.fov);
            let fw = (cam.at - cam.eye).normalize();
            let up0 = if fw.cross(glam::Vec3::Y).length() < 1e-3 { glam::Vec3::Z } else { glam::Vec3::Y };
            let right = fw.cross(up0).normalize();
            let up = right.cross(fw);
            // One tracer for primary and AO rays: blocks stay cached between
            // them. Rays go in batches of RENDER_BATCH, so the tracer's
            // memory follows the batch, not the picture or the samples.
            let bar = Bar::new();
            let overall = Overall { bar: &bar, before: Cell::new(0), total: Cell::new(rays.len() as u64) };
            let mut tracer = mlbvh::trace::Tracer::new(
                &f,
                &device,
                mlbvh::trace::TraceOptions { ram_budget, ..Default::default() },
            )?
            .with_progress(&overall);
            let mut run = |rays: &[mlbvh::trace::Ray], query| -> mlbvh::Result<Vec<mlbvh::trace::Hit>> {
                let (hits, _) = tracer.trace(rays, query)?;
                overall.before.set(overall.before.get() + rays.len() as u64);
                Ok(hits)
            };
            let tt = Instant::now();
            let mut hits = Vec::with_capacity(rays.len());
            for chunk in rays.chunks(RENDER_BATCH) {
                hits.extend(run(chunk, mlbvh::trace::Query::Closest)?);
            }
            // Hit points, and normals from their screen-space neighbours
            // (the hit records carry no normal; this needs no triangle data).
            let p = |i: usize| hits[i].is_hit().then(|| rays[i].origin() + rays[i].dir() * hits[i].t);
            let normal = |x: usize, y: usize| -> Option<glam::Vec3> {
                let c = p(y * w + x)?;
                let dx = if x + 1 < w { p(y * w + x + 1).map(|q| q - c) } else { None }
                    .or_else(|| if x > 0 { p(y * w + x - 1).map(|q| c - q) } else { None })?;
                let dy = if y + 1 < h { p((y + 1) * w + x).map(|q| q - c) } else { None }
                    .or_else(|| if y > 0 { p((y - 1) * w + x).map(|q| c - q) } else { None })?;
                let n = dy.cross(dx).normalize_or_zero();
                if n == glam::Vec3::ZERO {
                    return None;
                }
                Some(if n.dot(rays[y * w + x].dir()) > 0.0 { -n } else { n })
            };
            let normals: Vec<Option<glam::Vec3>> = (0..w * h).map(|i| normal(i % w, i / w)).collect();
            let radius = (hi - lo).length() * 0.5;
            let mut value = vec![0f32; w * h];
            let mut ao_rays = 0u64;
            match shade {
                Shade::Depth => {
                    for (v, hit) in value.iter_mut().zip(&hits) {
                        *v = if hit.is_hit() { hit.t } else { f32::INFINITY };
                    }
                }
                Shade::Normal => {}
                Shade::Ao => {
                    // Cosine-weighted hemisphere rays, any hit, within a tenth of the scene.
                    let mut seed = 0x9E37_79B9u32;
                    let mut rnd = move || {
                        seed ^= seed << 13;
                        seed ^= seed >> 17;
                        seed ^= seed << 5;
                        seed as f32 / u32::MAX as f32
                    };
                    let shaded =
                        (0..w * h).filter(|&i| normals[i].is_some() && p(i).is_some()).count() as u64;
                    overall.before.set(0);
                    overall.total.set(shaded * ao_samples as u64);
                    let mut open = vec![0u32; w * h];
                    let mut ao = Vec::with_capacity(RENDER_BATCH.min((shaded * ao_samples as u64) as usize));
                    let mut owner: Vec<u32> = Vec::with_capacity(ao.capacity());
                    let mut flush =
                        |ao: &mut Vec<mlbvh::trace::Ray>, owner: &mut Vec<u32>| -> mlbvh::Result<()> {
                            let occl = run(ao, mlbvh::trace::Query::Any)?;
                            for (k, o) in occl.iter().enumerate() {
                                if !o.is_hit() {
                                    open[owner[k] as usize] += 1;
                                }
                            }
                            ao_rays += ao.len() as u64;
                            ao.clear();
                            owner.clear();
                            Ok(())
                        };
                    for (i, n) in normals.iter().enumerate() {
                        let (Some(n), Some(pt)) = (*n, p(i)) else { continue };
                        let t = if n.x.abs() < 0.9 { glam::Vec3::X } else { glam::Vec3::Y };
                        let b1 = n.cross(t).normalize();
                        let b2 = n.cross(b1);
                        for _ in 0..ao_samples {
                            let (r1, r2) = (rnd(), rnd());
                            let phi = std::f32::consts::TAU * r1;
                            let (sr, z) = (r2.sqrt(), (1.0 - r2).max(0.0).sqrt());
                            let d = b1 * (sr * phi.cos()) + b2 * (sr * phi.sin()) + n * z;
                            ao.push(mlbvh::trace::Ray::new(pt + n * radius * 1e-4, d, 0.0, radius * 0.3));
                            owner.push(i as u32);
                            if ao.len() == RENDER_BATCH {
                                flush(&mut ao, &mut owner)?;
                            }
                        }
                    }
                    if !ao.is_empty() {
                        flush(&mut ao, &mut owner)?;
                    }
                    for i in 0..w * h {
                        value[i] = if normals[i].is_some() {
                            open[i] as f32 / ao_samples.max(1) as f32
                        } else {
                            1.0
                        };
                    }
                }
            }
            let trace_secs = tt.elapsed().as_secs_f64();
            bar.clear();
            let img_err =
                |e: String| mlbvh::Error::Io { path: output.clone(), source: std::io::Error::other(e) };
            let mut image_file = std::io::BufWriter::with_capacity(1 << 20, image_file);
            if ext == "exr" {
                use exr::prelude::{Image, SpecificChannels, Vec2, WritableImage};
                let (v, c) = (&value, w);
                let n = &normals;
                let channels = SpecificChannels::rgb(|Vec2(x, y): Vec2<usize>| -> (f32, f32, f32) {
                    match shade {
                        Shade::Normal => n[y * c + x].map_or((0.0, 0.0, 0.0), |q| (q.x, q.y, q.z)),
                        _ => (v[y * c + x], v[y * c + x], v[y * c + x]),
                    }
                });
                Image::from_channels((w, h), channels)
                    .write()
                    .to_buffered(&mut image_file)
                    .map_err(|e| img_err(e.to_string()))?;
            } else {
                let finite: Vec<f32> = value.iter().copied().filter(|x| x.is_finite()).collect();
                let (dmin, dmax) = finite.iter().fold((f32::MAX, 0f32), |(a, b), &x| (a.min(x), b.max(x)));
                let mut img = image::RgbImage::new(width, height);
                let light = (up * 0.8 - fw * 0.6 + right * 0.3).normalize();
                for i in 0..w * h {
                    let rgb = match (shade, normals[i]) {
                        (_, None) if !hits[i].is_hit() => [30, 34, 40],
                        (Shade::Normal, Some(q)) => [q.x, q.y, q.z].map(|c| ((c * 0.5 + 0.5) * 255.0) as u8),
                        (Shade::Depth, _) => {
                            let g = 1.0 - (value[i] - dmin) / (dmax - dmin).max(1e-20);
                            [(g * 255.0) as u8; 3]
                        }
                        (Shade::Ao, n) => {
                            // AO times a soft key light, gamma-encoded.
                            let key = n.map_or(1.0, |q| 0.35 + 0.65 * q.dot(light).max(0.0));
                            let g = (value[i].clamp(0.0, 1.0) * key).powf(1.0 / 2.2);
                            [(g * 240.0 + 10.0) as u8, (g * 235.0 + 12.0) as u8, (g * 225.0 + 18.0) as u8]
                        }
                        _ => [128, 128, 128],
                    };
                    img.put_pixel((i % w) as u32, (i / w) as u32, image::Rgb(rgb));
                }
                img.write_to(&mut image_file, image::ImageFormat::Png).map_err(|e| img_err(e.to_string()))?;
            }
            image_file.into_inner().map_err(|e| img_err(e.error().to_string()))?.commit()?;
            let hitc = hits.iter().filter(|x| x.is_hit()).count();
            eprintln!(
                "{}: {w}x{h}, {hitc} primary hits, {ao_rays} AO rays, traced in {trace_secs:.2} s on {}; total {:.2} s",
                output.display(),
                device.adapter(),
                t0.elapsed().as_secs_f64()
            );
            if json {
                println!(
                    "{}",
                    json!({ "output": output, "width": w, "height": h, "primary_hits": hitc, "ao_rays": ao_rays,
                    "backend": device.name(), "seconds": { "trace": trace_secs, "total": t0.elapsed().as_secs_f64() } })
                );
            }
            Ok(())
        }
        Command::Verify { file, json } => {
            let f = mlbvh::format::MlbvhFile::open(&file)?;
            f.verify()?;
            eprintln!("{}: sound ({} blocks checked)", file.display(), f.header().blocks);
            if json {
                println!("{}", json!({ "file": file, "ok": true, "blocks": f.header().blocks }));
            }
            Ok(())
        }
    }
}

/// A one-line progress display on stderr, only when it is a terminal.
struct Bar {
    on: bool,
    last: Cell<Option<Instant>>,
}

impl Bar {
    fn new() -> Bar {
        Bar { on: std::io::stderr().is_terminal(), last: Cell::new(None) }
    }
    fn clear(&self) {
        if self.on && self.last.get().is_some() {
            eprint!("\r{:60}\r", "");
        }
    }
}

impl Progress for Bar {
    fn update(&self, stage: &'static str, done: u64, total: u64) {
        if !self.on || self.last.get().is_some_and(|t| t.elapsed().as_millis() < 100 && done < total) {
            return;
        }
        self.last.set(Some(Instant::now()));
        let pct = if total == 0 { 100.0 } else { 100.0 * done as f64 / total as f64 };
        eprint!("\r{stage:>9} {pct:5.1}% ({done}/{total})    ");
    }
}

/// A usage error as one line (clap's first paragraph, without its tips
/// and usage block), exit code 2; help and version print whole, exit 0.
fn usage_error(e: clap::Error) -> ExitCode {
    use clap::error::ErrorKind;
    if matches!(e.kind(), ErrorKind::DisplayHelp | ErrorKind::DisplayVersion) {
        let _ = e.print();
        return ExitCode::SUCCESS;
    }
    let text = e.render().to_string();
    let mut line = text
        .lines()
        .skip_while(|l| l.trim().is_empty())
        .take_while(|l| !l.trim().is_empty())
        .map(str::trim)
        .collect::<Vec<_>>()
        .join(" ");
    if e.kind() == ErrorKind::DisplayHelpOnMissingArgumentOrSubcommand || line.is_empty() {
        let names: Vec<String> = Cli::command().get_subcommands().map(|c| c.get_name().to_string()).collect();
        line = format!("no command given (one of {})", names.join(", "));
    }
    let line = line.strip_prefix("error: ").unwrap_or(&line);
    let sub = std::env::args_os().skip(1).find_map(|a| {
        let a = a.to_str()?.to_string();
        Cli::command().get_subcommands().any(|c| c.get_name() == a).then_some(a)
    });
    match sub {
        Some(sub) => match line.strip_suffix(" found") {
            Some(arg) if e.kind() == ErrorKind::UnknownArgument => {
                eprintln!("mlbvh: error: {arg} for '{sub}' (see mlbvh {sub} --help)")
            }
            _ => eprintln!("mlbvh: error: {line} (see mlbvh {sub} --help)"),
        },
        None => eprintln!("mlbvh: error: {line} (see mlbvh --help)"),
    }
    ExitCode::from(2)
}

/// On SIGTERM, SIGINT or SIGHUP: remove this process's temporary files
/// (a build's, a trace's, a render's), say so in one line, and exit with
/// 128 + the signal.
#[cfg(unix)]
fn clean_up_on_signals() {
    use signal_hook::consts::{SIGHUP, SIGINT, SIGTERM};
    let Ok(mut signals) = signal_hook::iterator::Signals::new([SIGTERM, SIGINT, SIGHUP]) else { return };
    std::thread::spawn(move || {
        if let Some(sig) = signals.forever().next() {
            let removed = mlbvh::format::remove_temporaries();
            let name = match sig {
                SIGTERM => "SIGTERM",
                SIGINT => "SIGINT",
                _ => "SIGHUP",
            };
            // An output already committed (render's .mlbvh) stays, whole.
            eprintln!(
                "mlbvh: error: stopped by {name}; its {removed} temporary file(s) removed (outputs already finished are kept)"
            );
            std::process::exit(128 + sig);
        }
    });
}

fn main() -> ExitCode {
    // A bug must still end as one line, not a backtrace.
    std::panic::set_hook(Box::new(|info| {
        eprintln!("mlbvh: internal error: {info}");
    }));
    let cli = match Cli::try_parse() {
        Ok(cli) => cli,
        Err(e) => return usage_error(e),
    };
    #[cfg(unix)]
    clean_up_on_signals();
    match std::panic::catch_unwind(|| run(cli)) {
        Ok(Ok(())) => ExitCode::SUCCESS,
        Ok(Err(e)) => {
            eprintln!("mlbvh: error: {e}");
            ExitCode::FAILURE
        }
        Err(_) => ExitCode::from(101),
    }
}
