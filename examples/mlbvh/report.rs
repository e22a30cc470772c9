//! What each verb reports: one value a verb, printed as human lines on
//! stderr and, with `--json`, as one JSON object on stdout. The JSON
//! keys are the CLI's interface (scripts and tests read them); they come
//! from these types' field names, so a rename here is a breaking change.
//! Library types are used as they serialise (the library's `serde`
//! feature) where their shape is the CLI's: `DropStats`, `StageSeconds`.
//! `TraceStats` and `BuildSeconds` are not: the CLI nests their seconds
//! under other keys and adds the load to the total.

use crate::sizes::mib;
use serde::Serialize;
use std::path::PathBuf;

/// A verb's result.
pub trait Report: Serialize {
    /// The human lines, without the last newline.
    fn human(&self) -> String;

    /// Prints the human lines to stderr and, with `json`, the JSON object
    /// as the last line of stdout (keys in sorted order).
    fn print(&self, json: bool) {
        eprintln!("{}", self.human());
        if json {
            // Through a `Value`: its map sorts the keys. A path that is not
            // UTF-8 has no JSON string: a bug-style one-line exit, as before.
            let v = serde_json::to_value(self).expect("a report serialises to JSON");
            println!("{v}");
        }
    }
}

#[derive(Serialize)]
pub struct MinMax<T> {
    pub min: T,
    pub max: T,
}

#[derive(Serialize)]
pub struct MinMaxMean<T> {
    pub min: T,
    pub max: T,
    pub mean: f64,
}

/// `blocks`: the scene sorted and cut into blocks.
#[derive(Serialize)]
pub struct Blocks {
    pub scene: String,
    pub triangles: u64,
    pub dropped: mlbvh::DropStats,
    pub blocks: usize,
    pub level: u32,
    pub blocks_at_level: u64,
    pub forced_splits: u64,
    pub block_triangles: MinMaxMean<u64>,
    /// The largest block's working set.
    pub max_block_bytes: u64,
    pub budget_bytes: u64,
    pub peak_gpu_bytes: u64,
    pub sort_segments: usize,
    pub backend: &'static str,
    pub adapter: String,
    /// Centroid bounds.
    pub bounds: MinMax<[f32; 3]>,
    pub seconds: BlocksSeconds,
    /// The blocking's digest, 16 hex digits.
    pub digest: String,
}

/// The load, and the library's stages beside it.
#[derive(Serialize)]
pub struct BlocksSeconds {
    pub load: f64,
    #[serde(flatten)]
    pub stages: mlbvh::builder::StageSeconds,
}

impl Report for Blocks {
    fn human(&self) -> String {
        let (t, load, s) = (&self.block_triangles, self.seconds.load, &self.seconds.stages);
        format!(
            "{} blocks at level {} ({} cells before merging, {} forced splits); \
             triangles per block {}..{}, mean {:.0}\n\
             largest block working set {} of budget {}; peak GPU {}; {} sort segment(s)\n\
             seconds: load {:.3}, bounds {:.3}, morton {:.3}, sort {:.3}, blocking {:.3}\n\
             digest {}",
            self.blocks,
            self.level,
            self.blocks_at_level,
            self.forced_splits,
            t.min,
            t.max,
            t.mean,
            mib(self.max_block_bytes),
            mib(self.budget_bytes),
            mib(self.peak_gpu_bytes),
            self.sort_segments,
            load,
            s.bounds,
            s.morton,
            s.sort,
            s.blocking,
            self.digest
        )
    }
}

/// `build`: a scene built into a file.
#[derive(Serialize)]
pub struct Build {
    pub scene: String,
    pub output: PathBuf,
    pub triangles: u64,
    pub dropped: mlbvh::DropStats,
    pub blocks: u32,
    pub references: u64,
    pub nodes: u64,
    pub sah: f64,
    pub file_bytes: u64,
    pub peak_gpu_bytes: u64,
    pub budget_bytes: u64,
    /// The blocks' triangles spilled to scratch (`--ram-budget`), 0 if none.
    pub spilled_bytes: u64,
    /// Sorted runs of the streamed blocking (1: sorted in memory), and
    /// their bytes on scratch (0 when not spilled).
    pub sort_runs: u32,
    pub run_bytes: u64,
    pub backend: &'static str,
    pub adapter: String,
    pub seconds: BuildSeconds,
    /// Time saved by building blocks at once (the CPU backend: one per
    /// core) and writing on a thread of its own:
    /// `sbvh + write - sbvh_and_write_wall`, `sbvh` summed over the blocks.
    pub write_overlap_seconds: f64,
}

/// `mlbvh::builder::file::BuildSeconds` and the load; `total` includes
/// the load.
#[derive(Serialize)]
pub struct BuildSeconds {
    pub load: f64,
    pub bounds: f64,
    pub morton: f64,
    pub sort: f64,
    pub blocking: f64,
    pub distribute: f64,
    pub sbvh: f64,
    pub write: f64,
    pub sbvh_and_write_wall: f64,
    pub top: f64,
    pub total: f64,
}

impl Report for Build {
    fn human(&self) -> String {
        let s = &self.seconds;
        format!(
            "{}: {} triangles in {} blocks, {} references ({:.3}x), {} nodes, SAH {:.2}, {}\n\
             seconds: load {:.2}, blocking {:.2}, distribute {:.2}, sbvh {:.2}, write {:.2} \
             (summed over blocks built at once, and the writer's thread: {:.2} wall, {:.2} s saved), \
             top {:.3}, total {:.2}",
            self.output.display(),
            self.triangles,
            self.blocks,
            self.references,
            self.references as f64 / self.triangles as f64,
            self.nodes,
            self.sah,
            mib(self.file_bytes),
            s.load,
            s.bounds + s.morton + s.sort + s.blocking,
            s.distribute,
            s.sbvh,
            s.write,
            s.sbvh_and_write_wall,
            self.write_overlap_seconds,
            s.top,
            // The build's own time, as the line always said it.
            s.total - s.load
        ) + &if self.spilled_bytes > 0 {
            format!("\n{} of triangles spilled to scratch and read back", mib(self.spilled_bytes))
        } else {
            String::new()
        } + &if self.run_bytes > 0 {
            format!("\nsorted in {} runs on scratch ({})", self.sort_runs, mib(self.run_bytes))
        } else {
            String::new()
        }
    }
}

/// `info`: a file's header, block table summary and depths.
#[derive(Serialize)]
pub struct Info {
    #[serde(skip)]
    pub file: PathBuf,
    pub version: u32,
    pub file_bytes: u64,
    pub triangles: u64,
    pub input_triangles: u64,
    pub references: u64,
    pub blocks: u32,
    pub top_nodes: u32,
    pub top_depth: usize,
    pub block_triangles: MinMax<u32>,
    /// Block section lengths.
    pub block_bytes: MinMax<u64>,
    pub block_depth: MinMaxMean<u32>,
    /// Top depth plus the deepest block.
    pub max_depth: u64,
    pub scene: MinMax<[f32; 3]>,
    pub sah: f64,
    pub leaf_size: u32,
    pub split_budget: f32,
    pub gpu_budget: u64,
}

impl Report for Info {
    fn human(&self) -> String {
        let (t, b, d) = (&self.block_triangles, &self.block_bytes, &self.block_depth);
        format!(
            "{}: mlbvh version {}, {} bytes\n\
             {} triangles ({} input), {} references, {} blocks, {} top-level nodes (depth {})\n\
             block triangles {}..{}, block sections {}..{}, block depths {}..{} (mean {:.1})\n\
             scene {:?} .. {:?}; SAH {:.2}; leaf size {}, split budget {}, built for a {} GPU budget",
            self.file.display(),
            self.version,
            self.file_bytes,
            self.triangles,
            self.input_triangles,
            self.references,
            self.blocks,
            self.top_nodes,
            self.top_depth,
            t.min,
            t.max,
            mib(b.min),
            mib(b.max),
            d.min,
            d.max,
            d.mean,
            self.scene.min,
            self.scene.max,
            self.sah,
            self.leaf_size,
            self.split_budget,
            mib(self.gpu_budget)
        )
    }
}

/// `trace`: rays traced into a hit file.
#[derive(Serialize)]
pub struct Trace {
    #[serde(skip)]
    pub file: PathBuf,
    pub rays: u64,
    pub hits: u64,
    pub invalid_rays: u64,
    pub mrays_per_s: f64,
    pub records: u64,
    pub records_skipped: u64,
    pub beams: u64,
    pub resident_beams: u64,
    /// The file's blocks.
    pub blocks: u32,
    pub file_bytes: u64,
    pub block_uploads: u64,
    pub gpu_evictions: u64,
    pub block_reads: u64,
    pub bytes_read: u64,
    pub bytes_uploaded: u64,
    pub batches: u64,
    pub batch_retries: u64,
    pub sweeps: u64,
    /// Share of the trace's time spent waiting for block reads.
    pub io_wait_share: f64,
    pub peak_gpu_bytes: u64,
    pub peak_ram_bytes: u64,
    pub budget_bytes: u64,
    pub ram_budget_bytes: u64,
    pub backend: &'static str,
    pub adapter: String,
    pub seconds: TraceSeconds,
}

/// The tracer's phases; `total` is tracing time only, not reading,
/// generating or writing rays and hits.
#[derive(Serialize)]
pub struct TraceSeconds {
    pub top: f64,
    pub cluster: f64,
    pub blocks: f64,
    pub io_wait: f64,
    pub read: f64,
    pub total: f64,
}

impl Trace {
    /// The report of `st`, traced in `seconds` on `device` (whose budget it
    /// states), through the file `file`.
    pub fn new(
        file: PathBuf,
        header: &mlbvh::format::Header,
        st: &mlbvh::trace::TraceStats,
        seconds: f64,
        device: &mlbvh::Device,
        ram_budget_bytes: u64,
    ) -> Trace {
        Trace {
            file,
            rays: st.rays,
            hits: st.hits,
            invalid_rays: st.invalid_rays,
            mrays_per_s: st.rays as f64 / seconds / 1e6,
            records: st.records,
            records_skipped: st.records_skipped,
            beams: st.beams,
            resident_beams: st.resident_beams,
            blocks: header.blocks,
            file_bytes: header.file_len,
            block_uploads: st.block_uploads,
            gpu_evictions: st.gpu_evictions,
            block_reads: st.block_reads,
            bytes_read: st.bytes_read,
            bytes_uploaded: st.bytes_uploaded,
            batches: st.batches,
            batch_retries: st.batch_retries,
            sweeps: st.sweeps,
            io_wait_share: st.io_wait_share(seconds),
            peak_gpu_bytes: st.peak_gpu_bytes,
            peak_ram_bytes: st.peak_ram_bytes,
            budget_bytes: device.budget(),
            ram_budget_bytes,
            backend: device.name(),
            adapter: device.adapter(),
            seconds: TraceSeconds {
                top: st.seconds_top,
                cluster: st.seconds_cluster,
                blocks: st.seconds_blocks,
                io_wait: st.seconds_io_wait,
                read: st.seconds_read,
                total: seconds,
            },
        }
    }
}

impl Report for Trace {
    fn human(&self) -> String {
        let s = &self.seconds;
        format!(
            "{}: {} rays, {} hits ({} invalid rays counted as misses), {:.2} Mrays/s on {}; \
             {} records, {} skipped; {} sweeps, {} batches, {} beams, {} block reads ({} of a {} file), \
             {} uploads ({}); peak RAM {} of {}; top {:.2} s, cluster {:.2} s, blocks {:.2} s, \
             I/O wait {:.2} s ({:.1}%, of {:.2} s reading)",
            self.file.display(),
            self.rays,
            self.hits,
            self.invalid_rays,
            self.mrays_per_s,
            self.adapter,
            self.records,
            self.records_skipped,
            self.sweeps,
            self.batches,
            self.beams,
            self.block_reads,
            mib(self.bytes_read),
            mib(self.file_bytes),
            self.block_uploads,
            mib(self.bytes_uploaded),
            mib(self.peak_ram_bytes),
            mib(self.ram_budget_bytes),
            s.top,
            s.cluster,
            s.blocks,
            s.io_wait,
            100.0 * self.io_wait_share,
            s.read
        )
    }
}

/// `render`: a picture written.
#[derive(Serialize)]
pub struct Render {
    pub output: PathBuf,
    pub width: usize,
    pub height: usize,
    pub primary_hits: usize,
    pub ao_rays: u64,
    pub backend: &'static str,
    #[serde(skip)]
    pub adapter: String,
    pub seconds: RenderSeconds,
}

#[derive(Serialize)]
pub struct RenderSeconds {
    /// Primary and AO rays.
    pub trace: f64,
    /// From the device's opening to the image's commit, a build included.
    pub total: f64,
}

impl Report for Render {
    fn human(&self) -> String {
        format!(
            "{}: {}x{}, {} primary hits, {} AO rays, traced in {:.2} s on {}; total {:.2} s",
            self.output.display(),
            self.width,
            self.height,
            self.primary_hits,
            self.ao_rays,
            self.seconds.trace,
            self.adapter,
            self.seconds.total
        )
    }
}

/// `verify`: every check passed (a failed one is an error instead).
#[derive(Serialize)]
pub struct Verify {
    pub file: PathBuf,
    pub ok: bool,
    pub blocks: u32,
}

impl Report for Verify {
    fn human(&self) -> String {
        format!("{}: sound ({} blocks checked)", self.file.display(), self.blocks)
    }
}
