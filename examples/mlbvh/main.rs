//! The mlbvh command line.
//!
//! ```text
//! cargo run --release --example mlbvh -- blocks SCENE [--gpu-budget 64MiB] [--backend auto|gpu|cpu] [--json]
//! ```
//!
//! SCENE is an `.obj`, `.gltf`, `.glb` or `.ply` file (optionally `.gz`),
//! or a generated scene: `synthetic:N[:SEED]` (N small random triangles),
//! `architecture:N[:SEED]` (a building of N triangles) or
//! `copies:K[:SEED]:PATH` (K copies of a scene file under random rigid
//! transforms).
//! Human-readable output goes to stderr; `--json` prints one JSON object as
//! the last line of stdout. Any error exits non-zero with one line.
//!
//! This file holds the arguments and one function a verb; `render` has its
//! own module, and every verb's result is a `report` type.

mod files;
mod progress;
mod render;
mod report;
mod scene;
mod sizes;

use clap::{Args, CommandFactory, Parser, Subcommand};
use files::{notice_removed, refuse_input};
use mlbvh::builder::BlockOptions;
use mlbvh::{Backend, Device, GpuOptions};
use progress::{Bar, Overall};
use report::Report;
use scene::{Cap, Input, parse_max_triangles};
use sizes::{parse_budget, parse_size};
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
    Blocks(BlocksArgs),
    /// Build a scene into a .mlbvh file.
    Build(BuildArgs),
    /// Print a .mlbvh file's header, block table summary, SAH and depths.
    Info(InfoArgs),
    /// Trace rays through a .mlbvh file (two-phase traversal) into a hit file.
    Trace(TraceArgs),
    /// Render a picture through the tracer: primary rays, then normal,
    /// depth or ambient-occlusion shading (AO by any-hit rays). A scene
    /// file is first built into STEM.mlbvh beside the image (refused if
    /// that exists: render it, or give --mlbvh), or into --mlbvh PATH.
    Render(render::RenderArgs),
    /// Check every checksum and every field of a .mlbvh file against the
    /// others (docs/FORMAT.md lists the checks).
    Verify(VerifyArgs),
    /// Write copies:K[:SEED]:PATH (K copies of a scan under random rigid
    /// transforms) as one binary PLY scene file, holding only the scan:
    /// the input of a scale test past RAM. Building the file gives the
    /// same .mlbvh as building the copies: spec.
    Generate(GenerateArgs),
}

#[derive(Args)]
struct GenerateArgs {
    /// copies:K[:SEED]:PATH
    scene: String,
    /// The PLY file to write.
    #[arg(short, long)]
    output: PathBuf,
}

#[derive(Args)]
struct BlocksArgs {
    /// Scene file (.obj, .gltf, .glb, .ply, optionally .gz), or generated:
    /// synthetic:N[:SEED], architecture:N[:SEED] (a building) or
    /// copies:K[:SEED]:PATH (K copies of PATH under random rigid transforms).
    scene: String,
    /// GPU memory budget, e.g. 16MiB, 1GiB, or bytes.
    #[arg(long, default_value = "256MiB", value_parser = parse_budget)]
    gpu_budget: u64,
    /// Where the stages run.
    #[arg(long, default_value = "auto")]
    backend: Backend,
    /// How blocks are cut: sah (subtrees of an SAH split of the scene
    /// that fit the budget) or morton (the paper's Morton cells).
    #[arg(long, default_value = "sah", value_parser = parse_cut)]
    cut: mlbvh::builder::cut::Cut,
    /// Most input triangles the scene may have (default: what physical
    /// memory holds through a build, at 128 bytes a triangle).
    #[arg(long, value_parser = parse_max_triangles)]
    max_triangles: Option<u64>,
    /// Print one JSON object as the last line of stdout.
    #[arg(long)]
    json: bool,
}

#[derive(Args)]
struct BuildArgs {
    /// Scene file (.obj, .gltf, .glb, .ply, optionally .gz), or generated:
    /// synthetic:N[:SEED], architecture:N[:SEED] (a building) or
    /// copies:K[:SEED]:PATH (K copies of PATH under random rigid transforms).
    scene: String,
    /// Output file.
    #[arg(short, long)]
    output: PathBuf,
    /// GPU memory budget each block's build must fit, e.g. 16MiB.
    #[arg(long, default_value = "256MiB", value_parser = parse_budget)]
    gpu_budget: u64,
    /// Most triangle references per leaf (1..=255).
    #[arg(long, default_value_t = 4, value_parser = clap::value_parser!(u32).range(1..=255))]
    leaf_size: u32,
    /// Where the stages run.
    #[arg(long, default_value = "auto")]
    backend: Backend,
    /// How blocks are cut: sah (subtrees of an SAH split of the scene
    /// that fit the budget) or morton (the paper's Morton cells).
    #[arg(long, default_value = "sah", value_parser = parse_cut)]
    cut: mlbvh::builder::cut::Cut,
    /// The tree over the blocks: sah (built on the host) or lbvh (the
    /// paper's Morton LBVH, on the device).
    #[arg(long, default_value = "sah", value_parser = parse_top)]
    top: mlbvh::builder::top::TopMethod,
    /// Most input triangles the scene may have (default: what physical
    /// memory holds through a build, at 128 bytes a triangle).
    #[arg(long, value_parser = parse_max_triangles)]
    max_triangles: Option<u64>,
    /// Host memory for the build, e.g. 4GiB: the scene file is streamed
    /// (parsed again on each pass rather than held), and where the build
    /// would pass half of it, it sorts in runs spilled to
    /// scratch and the blocks' triangles are spilled too (scratch beside
    /// the output, removed when the build ends) (default: half of physical
    /// memory, and the scene loaded whole unless its file is past a
    /// sixteenth of that).
    #[arg(long, value_parser = parse_size)]
    ram_budget: Option<u64>,
    /// Folder for the scratch file of --ram-budget (default: the output's).
    #[arg(long)]
    scratch: Option<PathBuf>,
    #[arg(long)]
    json: bool,
}

#[derive(Args)]
struct InfoArgs {
    file: PathBuf,
    #[arg(long)]
    json: bool,
}

#[derive(Args)]
struct TraceArgs {
    file: PathBuf,
    /// Ray file: 32 bytes a ray, ox oy oz tmin dx dy dz tmax as f32.
    #[arg(long, conflicts_with = "random")]
    rays: Option<PathBuf>,
    /// N random rays: origin uniform in the scene box, direction uniform on the sphere.
    #[arg(long)]
    random: Option<usize>,
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Hit file: 16 bytes a ray, t tri u v.
    #[arg(short, long)]
    output: PathBuf,
    /// Any hit (occlusion) instead of closest hit.
    #[arg(long)]
    any: bool,
    /// RAM for everything the tracer holds: cached blocks, the read-ahead,
    /// and the rays, hits and records of the sweep being traced.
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
    /// Rays traced together where the blocks stay cached in RAM or on the
    /// GPU (where they cannot, a sweep takes all the RAM budget leaves),
    /// and most rays of a GPU batch; 1..=16777216. Rays are read or made,
    /// and hits written, a sweep at a time.
    #[arg(long, default_value_t = 1 << 20)]
    batch: usize,
    /// Where the tracer runs.
    #[arg(long, default_value = "auto")]
    backend: Backend,
    #[arg(long)]
    json: bool,
}

#[derive(Args)]
struct VerifyArgs {
    file: PathBuf,
    #[arg(long)]
    json: bool,
}

/// Most rays a trace batch may hold (512 MiB of rays, 256 MiB of hits).
const MAX_BATCH: usize = 1 << 24;

fn run(cli: Cli) -> mlbvh::Result<()> {
    match cli.command {
        Command::Blocks(a) => {
            let json = a.json;
            blocks(a)?.print(json)
        }
        Command::Build(a) => {
            let json = a.json;
            build(a)?.print(json)
        }
        Command::Info(a) => info(&a.file)?.print(a.json),
        Command::Trace(a) => {
            let json = a.json;
            trace(a)?.print(json)
        }
        Command::Render(a) => {
            let json = a.json;
            render::render(a)?.print(json)
        }
        Command::Verify(a) => verify(&a.file)?.print(a.json),
        Command::Generate(a) => generate(a)?,
    }
    Ok(())
}

fn generate(a: GenerateArgs) -> mlbvh::Result<()> {
    use mlbvh::TriangleSource;
    let not_copies = || mlbvh::Error::InvalidOption {
        name: "scene",
        what: format!("{}: generate writes copies:K[:SEED]:PATH", a.scene),
    };
    if !a.scene.starts_with("copies:") {
        return Err(not_copies());
    }
    let Input::Copies(copies, base) = Input::load(Path::new(&a.scene), Cap::new(None), false)? else {
        return Err(not_copies());
    };
    refuse_input(&a.output, "-o", base.files())?;
    let t = Instant::now();
    let file = mlbvh::format::AtomicFile::create(&a.output)?;
    notice_removed(file.removed_stale());
    let mut out = std::io::BufWriter::with_capacity(1 << 20, file);
    let bar = Bar::new(false);
    let io_err = |e| mlbvh::Error::Io { path: a.output.clone(), source: e };
    let bytes = copies.write_ply(&mut out, &bar).map_err(io_err)?;
    bar.clear();
    out.into_inner().map_err(|e| io_err(e.into_error()))?.commit()?;
    println!(
        "{}: {} triangles ({} copies), {} bytes in {:.1} s",
        a.output.display(),
        copies.input_triangles(),
        copies.copies(),
        bytes,
        t.elapsed().as_secs_f64()
    );
    Ok(())
}

/// The device for `backend` within `gpu_budget`; where it is not the
/// one asked for (auto without a GPU), a notice line says why.
fn open_device(backend: Backend, gpu_budget: u64) -> mlbvh::Result<Device> {
    let (device, notice) =
        Device::open(backend, GpuOptions { budget_bytes: gpu_budget, ..Default::default() })?;
    if let Some(n) = notice {
        eprintln!("notice: {n}");
    }
    Ok(device)
}

/// The scene `scene` loaded within `cap`, refused where one of `outputs`
/// (a path and the flag that named it) is a file the load read (nothing
/// is written before the load), and the seconds it took.
fn load_scene(
    scene: &Path,
    cap: Cap,
    outputs: &[(&Path, &str)],
    stream: bool,
) -> mlbvh::Result<(Input, f64)> {
    let t = Instant::now();
    let input = Input::load(scene, cap, stream)?;
    for (path, flag) in outputs {
        refuse_input(path, flag, input.files())?;
    }
    Ok((input, t.elapsed().as_secs_f64()))
}

/// A scene loaded for a verb and the device it runs on.
struct Loaded {
    input: Input,
    /// Seconds the load took.
    load: f64,
    device: Device,
}

/// [`load_scene`], said on stderr (`detail`: the dropped triangles by
/// kind), then the device for `backend` within `gpu_budget`, its backend
/// and adapter said too.
fn load_and_open(
    scene: &str,
    cap: Cap,
    outputs: &[(&Path, &str)],
    backend: Backend,
    gpu_budget: u64,
    detail: bool,
    stream: bool,
) -> mlbvh::Result<Loaded> {
    let (input, load) = load_scene(Path::new(scene), cap, outputs, stream)?;
    let (n, dropped) = (input.source().len(), input.dropped());
    if detail {
        eprintln!(
            "loaded {scene}: {n} triangles ({} dropped: {} non-finite, {} degenerate) in {load:.2} s",
            dropped.total(),
            dropped.non_finite,
            dropped.degenerate
        );
    } else {
        eprintln!("loaded {scene}: {n} triangles ({} dropped) in {load:.2} s", dropped.total());
    }
    let device = open_device(backend, gpu_budget)?;
    eprintln!("backend {} on {}", device.name(), device.adapter());
    Ok(Loaded { input, load, device })
}

/// Builds `input` into `out` on `device` (stale temporaries beside `out`
/// removed first, and said): the path `build` and `render` share.
fn build_into(
    device: &Device,
    input: &Input,
    options: &mlbvh::builder::file::BuildOptions,
    out: &Path,
    bar: &Bar,
) -> mlbvh::Result<mlbvh::builder::file::BuildReport> {
    notice_removed(&mlbvh::format::remove_stale_temporaries(out));
    mlbvh::builder::file::build_file(device, input.source(), options, out, bar)
}

/// Smallest and largest of `v`, 0 for none.
fn min_max<T: Ord + Copy + Default>(v: impl Iterator<Item = T> + Clone) -> report::MinMax<T> {
    report::MinMax { min: v.clone().min().unwrap_or_default(), max: v.max().unwrap_or_default() }
}

fn blocks(a: BlocksArgs) -> mlbvh::Result<report::Blocks> {
    let Loaded { input, load, device } =
        load_and_open(&a.scene, Cap::new(a.max_triangles), &[], a.backend, a.gpu_budget, true, false)?;
    let (src, dropped) = (input.source(), input.dropped());
    let options = BlockOptions { cut: a.cut, ..Default::default() };
    let bar = Bar::new(a.json);
    let r = mlbvh::builder::block_scene_with(&device, src, &options, &bar)?;
    bar.clear();
    let sizes = min_max(r.blocks().iter().map(|b| b.len));
    let n = r.blocks().len();
    let mean = if n == 0 { 0.0 } else { r.blocks().iter().map(|b| b.len).sum::<u64>() as f64 / n as f64 };
    Ok(report::Blocks {
        scene: a.scene,
        triangles: src.len(),
        dropped,
        blocks: n,
        level: r.blocking.level,
        blocks_at_level: r.blocking.blocks_at_level,
        forced_splits: r.blocking.forced_splits,
        max_block_bytes: if n == 0 { 0 } else { options.working_set.bytes(sizes.max, device.budget()) },
        block_triangles: report::MinMaxMean { min: sizes.min, max: sizes.max, mean },
        budget_bytes: device.budget(),
        peak_gpu_bytes: r.peak_gpu_bytes,
        sort_segments: r.segments,
        backend: device.name(),
        adapter: device.adapter(),
        bounds: report::MinMax { min: r.bounds.min.to_array(), max: r.bounds.max.to_array() },
        seconds: report::BlocksSeconds { load, stages: r.seconds },
        digest: format!("{:016x}", r.digest()),
    })
}

fn build(a: BuildArgs) -> mlbvh::Result<report::Build> {
    mlbvh::format::check_output(&a.output)?;
    // Before any work, the file the user named; after the load (nothing
    // is written before it), every file the load read, such as a glTF's
    // buffers, as the loader resolved them.
    if !scene::is_generated(&a.scene) {
        refuse_input(&a.output, "-o", &[PathBuf::from(&a.scene)])?;
    }
    let outputs = [(a.output.as_path(), "-o")];
    let ram_budget = a.ram_budget.or_else(mlbvh::builder::file::default_ram_budget);
    // A RAM budget given streams the scene file (parsed on every pass, not
    // held), and so does the default one for a file past a sixteenth of
    // it (loaded, a binary PLY takes about twice its bytes, a gzipped one
    // up to eight times).
    let file_bytes = std::fs::metadata(&a.scene).map(|m| m.len()).ok();
    let stream = a.ram_budget.is_some() || file_bytes.zip(ram_budget).is_some_and(|(f, r)| f > r / 16);
    let cap = if stream && a.max_triangles.is_none() { Cap::ids() } else { Cap::new(a.max_triangles) };
    let Loaded { input, load, device } =
        load_and_open(&a.scene, cap, &outputs, a.backend, a.gpu_budget, false, stream)?;
    let dropped = input.dropped();
    let options = mlbvh::builder::file::BuildOptions {
        sbvh: mlbvh::builder::sbvh::SbvhOptions { max_leaf: a.leaf_size, ..Default::default() },
        blocks: BlockOptions { cut: a.cut, ..Default::default() },
        top: a.top,
        ram_budget,
        scratch: a.scratch.clone(),
    };
    let bar = Bar::new(a.json);
    let r = build_into(&device, &input, &options, &a.output, &bar)?;
    bar.clear();
    let s = r.seconds;
    Ok(report::Build {
        scene: a.scene,
        output: a.output,
        triangles: r.triangles,
        dropped,
        blocks: r.blocks,
        references: r.references,
        nodes: r.nodes,
        sah: r.sah,
        file_bytes: r.file_bytes,
        peak_gpu_bytes: r.peak_gpu_bytes,
        budget_bytes: device.budget(),
        spilled_bytes: r.spilled_bytes,
        sort_runs: r.sort_runs,
        run_bytes: r.run_bytes,
        backend: device.name(),
        adapter: device.adapter(),
        seconds: report::BuildSeconds {
            load,
            bounds: s.bounds,
            morton: s.morton,
            sort: s.sort,
            blocking: s.blocking,
            distribute: s.distribute,
            sbvh: s.sbvh,
            write: s.write,
            sbvh_and_write_wall: s.build_write,
            top: s.top,
            total: s.total + load,
        },
        write_overlap_seconds: (s.sbvh + s.write - s.build_write).max(0.0),
    })
}

fn info(file: &Path) -> mlbvh::Result<report::Info> {
    let f = mlbvh::format::MlbvhFile::open(file)?;
    // open() accepts a cut file (a tracer can name the missing block);
    // info refuses it rather than describe what is not there.
    f.check_complete()?;
    let h = *f.header();
    let b = f.blocks();
    let top_depth = mlbvh::bvh::depth(f.top());
    let depths = min_max(b.iter().map(|e| e.depth));
    let mean = b.iter().map(|e| e.depth as f64).sum::<f64>() / b.len().max(1) as f64;
    Ok(report::Info {
        file: file.to_path_buf(),
        version: h.version,
        file_bytes: h.file_len,
        triangles: h.triangles,
        input_triangles: h.input_triangles,
        references: h.references,
        blocks: h.blocks,
        top_nodes: h.top_nodes,
        top_depth,
        block_triangles: min_max(b.iter().map(|e| e.triangles)),
        block_bytes: min_max(b.iter().map(|e| e.length)),
        max_depth: top_depth as u64 + depths.max as u64,
        block_depth: report::MinMaxMean { min: depths.min, max: depths.max, mean },
        scene: report::MinMax { min: h.scene_min, max: h.scene_max },
        sah: h.sah,
        leaf_size: h.leaf_size,
        split_budget: h.split_budget,
        gpu_budget: h.gpu_budget,
    })
}

/// Where a trace's rays come from, as the tracer takes them: a ray file,
/// or the generator (whose sequence does not depend on the batching).
enum RaySource {
    File(mlbvh::trace::RayReader),
    Random(mlbvh::trace::RayIter<std::iter::Take<mlbvh::trace::RandomRays>>),
}

impl RaySource {
    fn open(a: &TraceArgs, h: &mlbvh::format::Header) -> mlbvh::Result<RaySource> {
        match (&a.rays, a.random) {
            (Some(p), None) => Ok(RaySource::File(mlbvh::trace::RayReader::open(p)?)),
            (None, Some(n)) => Ok(RaySource::Random(mlbvh::trace::RayIter(
                mlbvh::trace::RandomRays::new(
                    glam::Vec3::from_array(h.scene_min),
                    glam::Vec3::from_array(h.scene_max),
                    a.seed,
                )
                .take(n),
            ))),
            _ => Err(mlbvh::Error::InvalidOption {
                name: "rays",
                what: "give --rays FILE or --random N".into(),
            }),
        }
    }
    /// Rays to come, where the file says (0 where it does not).
    fn total(&self) -> u64 {
        use mlbvh::trace::RaySource as _;
        self.remaining().unwrap_or(0)
    }
}

impl mlbvh::trace::RaySource for RaySource {
    fn next_rays(&mut self, max: usize, out: &mut Vec<mlbvh::trace::Ray>) -> mlbvh::Result<usize> {
        match self {
            RaySource::File(r) => r.next_rays(max, out),
            RaySource::Random(r) => r.next_rays(max, out),
        }
    }
    fn remaining(&self) -> Option<u64> {
        match self {
            RaySource::File(r) => r.remaining(),
            RaySource::Random(r) => r.remaining(),
        }
    }
}

fn trace(a: TraceArgs) -> mlbvh::Result<report::Trace> {
    let batch = a.batch;
    if !(1..=MAX_BATCH).contains(&batch) {
        return Err(mlbvh::Error::InvalidOption {
            name: "batch",
            what: format!("{batch} rays is not in 1..={MAX_BATCH}"),
        });
    }
    let mut inputs = vec![a.file.clone()];
    inputs.extend(a.rays.clone());
    refuse_input(&a.output, "-o", &inputs)?;
    let f = mlbvh::format::MlbvhFile::open(&a.file)?;
    f.check_complete()?;
    let h = *f.header();
    let mut source = RaySource::open(&a, &h)?;
    let total = source.total();
    let query = if a.any { mlbvh::trace::Query::Any } else { mlbvh::trace::Query::Closest };
    // Refused up front rather than after hours of tracing.
    let need = total.saturating_mul(size_of::<mlbvh::trace::Hit>() as u64);
    if let Some(free) = files::free_bytes(&a.output).filter(|&f| f < need) {
        return Err(mlbvh::Error::Output {
            path: a.output.clone(),
            what: format!("{total} hits need {need} bytes, and its file system has {free} free"),
        });
    }
    // Opened first: an unwritable output fails before any work.
    let out = mlbvh::format::AtomicFile::create(&a.output)?;
    notice_removed(out.removed_stale());
    let mut out = std::io::BufWriter::with_capacity(1 << 20, out);
    let io_err = |e| mlbvh::Error::Io { path: a.output.clone(), source: e };
    let device = open_device(a.backend, a.gpu_budget)?;
    let options = mlbvh::trace::TraceOptions {
        ram_budget: a.ram_budget,
        batch,
        gpu_cache: a.gpu_cache.unwrap_or(u64::MAX),
    };
    let t = Instant::now();
    let bar = Bar::new(a.json);
    let overall = Overall::new(&bar, total);
    let mut tracer = mlbvh::trace::Tracer::new(&f, &device, options)?.with_progress(&overall);
    // Tracing time only: not writing hits (rays are read or made as the
    // tracer takes them, inside its time).
    let mut secs = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let mut writing = 0.0;
    // The tracer hands the hits over in ray order, a sweep at a time.
    let st = tracer.trace_stream(&mut source, query, |_, hits| {
        let t = Instant::now();
        out.write_all(bytemuck::cast_slice::<mlbvh::trace::Hit, u8>(hits)).map_err(io_err)?;
        writing += t.elapsed().as_secs_f64();
        Ok(())
    })?;
    secs += t.elapsed().as_secs_f64() - writing;
    bar.clear();
    out.into_inner().map_err(|e| io_err(e.into_error()))?.commit()?;
    Ok(report::Trace::new(a.file, &h, &st, secs, &device, a.ram_budget))
}

fn verify(file: &Path) -> mlbvh::Result<report::Verify> {
    let f = mlbvh::format::MlbvhFile::open(file)?;
    f.verify()?;
    Ok(report::Verify { file: file.to_path_buf(), ok: true, blocks: f.header().blocks })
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
    files::clean_up_on_signals();
    match std::panic::catch_unwind(|| run(cli)) {
        Ok(Ok(())) => ExitCode::SUCCESS,
        Ok(Err(e)) => {
            eprintln!("mlbvh: error: {e}");
            ExitCode::FAILURE
        }
        Err(_) => ExitCode::from(101),
    }
}

/// A `--cut` value.
fn parse_cut(s: &str) -> Result<mlbvh::builder::cut::Cut, String> {
    use mlbvh::builder::cut::Cut;
    match s {
        "sah" => Ok(Cut::Sah),
        "morton" => Ok(Cut::Morton),
        _ => Err(format!("{s:?} is not sah or morton")),
    }
}

/// A `--top` value.
fn parse_top(s: &str) -> Result<mlbvh::builder::top::TopMethod, String> {
    use mlbvh::builder::top::TopMethod;
    match s {
        "sah" => Ok(TopMethod::Sah),
        "lbvh" => Ok(TopMethod::Lbvh),
        _ => Err(format!("{s:?} is not sah or lbvh")),
    }
}
