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

use clap::{Parser, Subcommand};
use mlbvh::build::{BlockOptions, Backend, Device, Progress, block_scene_with};
use std::cell::Cell;
use std::io::IsTerminal;
use mlbvh::scene::synthetic::Soup;
use mlbvh::{GpuOptions, Scene, TriangleSource};
use serde_json::json;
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
        #[arg(long, default_value = "256MiB", value_parser = parse_size)]
        gpu_budget: u64,
        /// Where the stages run.
        #[arg(long, default_value = "auto")]
        backend: Backend,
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
        #[arg(long, default_value = "256MiB", value_parser = parse_size)]
        gpu_budget: u64,
        /// Most triangle references per leaf (1..=255).
        #[arg(long, default_value_t = 4)]
        leaf_size: u32,
        /// Where the stages run.
        #[arg(long, default_value = "auto")]
        backend: Backend,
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
        /// GPU memory for rays, records, hits and the current block.
        #[arg(long, default_value = "256MiB", value_parser = parse_size)]
        gpu_budget: u64,
        /// Where the tracer runs.
        #[arg(long, default_value = "auto")]
        backend: Backend,
        #[arg(long)]
        json: bool,
    },
    /// Check every checksum and every block's structure of a .mlbvh file.
    Verify {
        file: std::path::PathBuf,
        #[arg(long)]
        json: bool,
    },
}

fn parse_size(s: &str) -> Result<u64, String> {
    let s = s.trim();
    let split = s.find(|c: char| !c.is_ascii_digit() && c != '.').unwrap_or(s.len());
    let (num, unit) = s.split_at(split);
    let v: f64 = num.parse().map_err(|_| format!("{s:?} is not a size like 64MiB"))?;
    let mul: u64 = match unit.trim().to_ascii_lowercase().as_str() {
        "" | "b" => 1,
        "k" | "kib" | "kb" => 1 << 10,
        "m" | "mib" | "mb" => 1 << 20,
        "g" | "gib" | "gb" => 1 << 30,
        "t" | "tib" | "tb" => 1 << 40,
        u => return Err(format!("unknown size unit {u:?} (use B, KiB, MiB, GiB)")),
    };
    Ok((v * mul as f64) as u64)
}

enum Input {
    File(Scene),
    Synthetic(Soup),
}

impl Input {
    fn load(spec: &str) -> mlbvh::Result<Input> {
        if let Some(rest) = spec.strip_prefix("synthetic:") {
            let mut parts = rest.split(':');
            let bad = || mlbvh::Error::InvalidOption { name: "scene", what: format!("{spec:?} is not synthetic:N[:SEED]") };
            let n: u64 = parts.next().and_then(|p| p.replace('_', "").parse().ok()).ok_or_else(bad)?;
            let seed: u64 = match parts.next() {
                Some(p) => p.parse().map_err(|_| bad())?,
                None => 1,
            };
            if n == 0 {
                return Err(mlbvh::Error::EmptyScene { name: spec.into(), input: 0, non_finite: 0, degenerate: 0 });
            }
            return Ok(Input::Synthetic(Soup::new(n, seed)));
        }
        Ok(Input::File(Scene::load(spec)?))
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
}

fn mib(b: u64) -> String {
    format!("{:.1} MiB", b as f64 / (1u64 << 20) as f64)
}

fn run(cli: Cli) -> mlbvh::Result<()> {
    match cli.command {
        Command::Blocks { scene, gpu_budget, backend, json } => {
            let t = Instant::now();
            let input = Input::load(&scene)?;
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
            let options = BlockOptions { gpu_budget, ..Default::default() };
            let (device, notice) = Device::open(backend, GpuOptions { budget_bytes: gpu_budget, max_binding_bytes: None, ..Default::default() })?;
            if let Some(n) = notice {
                eprintln!("notice: {n}");
            }
            eprintln!("backend {} on {}", device.name(), device.adapter());
            let bar = Bar::new();
            let r = block_scene_with(&device, src, &options, &bar)?;
            bar.clear();
            let sizes: Vec<u64> = r.blocks().iter().map(|b| b.len).collect();
            let (min, max) = (sizes.iter().copied().min().unwrap_or(0), sizes.iter().copied().max().unwrap_or(0));
            let mean = if sizes.is_empty() { 0.0 } else { sizes.iter().sum::<u64>() as f64 / sizes.len() as f64 };
            let max_block_bytes = if sizes.is_empty() { 0 } else { options.working_set.bytes(max, gpu_budget) };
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
                    "dropped": { "non_finite": dropped.non_finite, "degenerate": dropped.degenerate },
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
        Command::Build { scene, output, gpu_budget, leaf_size, backend, json } => {
            let t = Instant::now();
            let input = Input::load(&scene)?;
            let load = t.elapsed().as_secs_f64();
            let src = input.source();
            let dropped = input.dropped();
            eprintln!("loaded {scene}: {} triangles ({} dropped) in {load:.2} s", src.len(), dropped.total());
            let (device, notice) = Device::open(backend, GpuOptions { budget_bytes: gpu_budget, ..Default::default() })?;
            if let Some(n) = notice {
                eprintln!("notice: {n}");
            }
            eprintln!("backend {} on {}", device.name(), device.adapter());
            let options = mlbvh::build::file::BuildOptions {
                blocks: BlockOptions { gpu_budget, ..Default::default() },
                sbvh: mlbvh::build::sbvh::SbvhOptions { max_leaf: leaf_size, ..Default::default() },
            };
            let bar = Bar::new();
            let r = mlbvh::build::file::build_file(&device, src, &options, &output, &bar)?;
            bar.clear();
            let s = r.seconds;
            eprintln!(
                "{}: {} triangles in {} blocks, {} references ({:.3}x), {} nodes, SAH {:.2}, {}",
                output.display(), r.triangles, r.blocks, r.references, r.references as f64 / r.triangles as f64, r.nodes, r.sah, mib(r.file_bytes)
            );
            let saved = (s.sbvh + s.write - s.build_write).max(0.0);
            eprintln!(
                "seconds: load {load:.2}, blocking {:.2}, distribute {:.2}, sbvh {:.2}, write {:.2} (on its own thread: sbvh+write took {:.2} wall, {saved:.2} s hidden), top {:.3}, total {:.2}",
                s.bounds + s.morton + s.sort + s.blocking, s.distribute, s.sbvh, s.write, s.build_write, s.top, s.total
            );
            if json {
                println!("{}", json!({
                    "scene": scene,
                    "output": output,
                    "triangles": r.triangles,
                    "dropped": { "non_finite": dropped.non_finite, "degenerate": dropped.degenerate },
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
                }));
            }
            Ok(())
        }
        Command::Info { file, json } => {
            let f = mlbvh::format::MlbvhFile::open(&file)?;
            let h = *f.header();
            let b = f.blocks();
            let tri: Vec<u32> = b.iter().map(|e| e.triangles).collect();
            let bytes: Vec<u64> = b.iter().map(|e| e.length).collect();
            let (tmin, tmax) = (tri.iter().min().copied().unwrap_or(0), tri.iter().max().copied().unwrap_or(0));
            let (bmin, bmax) = (bytes.iter().min().copied().unwrap_or(0), bytes.iter().max().copied().unwrap_or(0));
            let top_depth = mlbvh::bvh::depth(f.top());
            let depths: Vec<u32> = b.iter().map(|e| e.depth).collect();
            let (dmin, dmax) = (depths.iter().min().copied().unwrap_or(0), depths.iter().max().copied().unwrap_or(0));
            let dmean = depths.iter().map(|&d| d as f64).sum::<f64>() / depths.len().max(1) as f64;
            eprintln!("{}: mlbvh version {}, {} bytes", file.display(), h.version, h.file_len);
            eprintln!("{} triangles ({} input), {} references, {} blocks, {} top-level nodes (depth {top_depth})", h.triangles, h.input_triangles, h.references, h.blocks, h.top_nodes);
            eprintln!("block triangles {tmin}..{tmax}, block sections {}..{}, block depths {dmin}..{dmax} (mean {dmean:.1})", mib(bmin), mib(bmax));
            eprintln!("scene {:?} .. {:?}; SAH {:.2}; leaf size {}, split budget {}, built for a {} GPU budget", h.scene_min, h.scene_max, h.sah, h.leaf_size, h.split_budget, mib(h.gpu_budget));
            if json {
                println!("{}", json!({
                    "version": h.version, "file_bytes": h.file_len, "triangles": h.triangles, "input_triangles": h.input_triangles,
                    "references": h.references, "blocks": h.blocks, "top_nodes": h.top_nodes, "top_depth": top_depth,
                    "block_triangles": { "min": tmin, "max": tmax }, "block_bytes": { "min": bmin, "max": bmax },
                    "block_depth": { "min": dmin, "max": dmax, "mean": dmean }, "max_depth": top_depth as u32 + dmax,
                    "scene": { "min": h.scene_min, "max": h.scene_max }, "sah": h.sah, "leaf_size": h.leaf_size,
                    "split_budget": h.split_budget, "gpu_budget": h.gpu_budget,
                }));
            }
            Ok(())
        }
        Command::Trace { file, rays, random, seed, output, any, ram_budget, gpu_budget, backend, json } => {
            let f = mlbvh::format::MlbvhFile::open(&file)?;
            let h = *f.header();
            let rays = match (rays, random) {
                (Some(p), None) => mlbvh::trace::read_rays(&p)?,
                (None, Some(n)) => mlbvh::trace::random_rays(n, glam::Vec3::from_array(h.scene_min), glam::Vec3::from_array(h.scene_max), seed),
                _ => return Err(mlbvh::Error::InvalidOption { name: "rays", what: "give --rays FILE or --random N".into() }),
            };
            let query = if any { mlbvh::trace::Query::Any } else { mlbvh::trace::Query::Closest };
            let (device, notice) = Device::open(backend, GpuOptions { budget_bytes: gpu_budget, ..Default::default() })?;
            if let Some(n) = notice {
                eprintln!("notice: {n}");
            }
            let options = mlbvh::trace::cpu::TraceOptions { query, ram_budget, ..Default::default() };
            let t = Instant::now();
            let (hits, st) = match &device {
                Device::Gpu(ctx) => mlbvh::trace::gpu::trace(ctx, &f, &rays, &options)?,
                Device::Cpu => mlbvh::trace::cpu::trace(&f, &rays, &options)?,
            };
            let secs = t.elapsed().as_secs_f64();
            let peak = device.gpu().map_or(0, |g| g.budget().peak());
            mlbvh::trace::write_hits(&output, &hits)?;
            let mrays = st.rays as f64 / secs / 1e6;
            eprintln!(
                "{}: {} rays, {} hits ({} invalid rays counted as misses), {mrays:.2} Mrays/s on {}; {} records, {} skipped; {} block reads ({}), {} uploads ({})",
                file.display(), st.rays, st.hits, st.invalid_rays, device.adapter(), st.records, st.records_skipped, st.block_reads, mib(st.bytes_read),
                st.block_uploads, mib(st.bytes_uploaded)
            );
            if json {
                println!("{}", json!({
                    "rays": st.rays, "hits": st.hits, "invalid_rays": st.invalid_rays, "mrays_per_s": mrays,
                    "records": st.records, "records_skipped": st.records_skipped,
                    "block_uploads": st.block_uploads, "block_reads": st.block_reads, "bytes_read": st.bytes_read, "bytes_uploaded": st.bytes_uploaded,
                    "peak_gpu_bytes": peak, "budget_bytes": gpu_budget, "backend": device.name(), "adapter": device.adapter(),
                    "seconds": { "top": st.seconds_top, "cluster": st.seconds_cluster, "blocks": st.seconds_blocks, "io_wait": 0.0, "total": secs },
                }));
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

fn main() -> ExitCode {
    // A bug must still end as one line, not a backtrace.
    std::panic::set_hook(Box::new(|info| {
        eprintln!("mlbvh: internal error: {info}");
    }));
    let cli = Cli::parse();
    match std::panic::catch_unwind(|| run(cli)) {
        Ok(Ok(())) => ExitCode::SUCCESS,
        Ok(Err(e)) => {
            eprintln!("mlbvh: error: {e}");
            ExitCode::FAILURE
        }
        Err(_) => ExitCode::from(101),
    }
}
