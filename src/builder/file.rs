//! The whole build (paper Algorithm 2): blocking, the blocks' triangles
//! distributed, one SBVH per block streamed to the file by a writer thread
//! while later blocks build (on the CPU backend, one block per core at
//! once), the top-level tree over the block roots ([`top`]), and the
//! atomic commit.

use super::sbvh::{self, SbvhOptions};
use super::{BlockOptions, block_scene_with, distribute, external, top};
use crate::bvh::{self, Aabb};
use crate::device::Device;
use crate::error::{Error, Result};
use crate::format::{self, Header, Writer};
use crate::progress::Progress;
use crate::scene::TriangleSource;
use std::path::Path;
use std::time::Instant;

/// Options of [`build_file`].
#[derive(Clone, Debug)]
pub struct BuildOptions {
    pub blocks: BlockOptions,
    pub sbvh: SbvhOptions,
    /// How the top level over the blocks is built.
    pub top: top::TopMethod,
    /// Host memory for the build, beside a fixed overhead (see
    /// [`external`]); by default [`default_ram_budget`], half of physical
    /// memory where it is known. `None`: no bound, everything in memory. Under a
    /// budget the build blocks in memory only where that takes at
    /// most half of it ([`IN_MEMORY_BLOCKING_BYTES`] a triangle), and
    /// otherwise streams the blocking through scratch files
    /// ([`external`]: sorted runs, then each block's triangles), with the
    /// same blocks and the same file, on either backend. `Cut::Morton`
    /// keeps the blocking's keys and ids in memory (12 bytes a triangle)
    /// and bounds only the blocks' triangles (40 bytes each), spilled past
    /// half the budget. Scratch files go beside the
    /// output (hidden temporaries of its name, removed when the build
    /// ends, however it ends, and by the next build of the same output
    /// after a crash) or to [`BuildOptions::scratch`].
    pub ram_budget: Option<u64>,
    /// The folder of the scratch files ([`BuildOptions::ram_budget`]),
    /// which must exist; `None`: the output's folder. A streamed build
    /// holds two at once, the sorted runs (48 bytes a triangle) and the
    /// blocks' triangles (40), so the folder needs about 88 bytes a
    /// triangle free beside the output. Each is named as a temporary of
    /// the output's name there, so the next build of that output with the
    /// same folder removes one a crash left.
    pub scratch: Option<std::path::PathBuf>,
}

impl Default for BuildOptions {
    fn default() -> Self {
        BuildOptions {
            blocks: BlockOptions::default(),
            sbvh: SbvhOptions::default(),
            top: top::TopMethod::default(),
            ram_budget: default_ram_budget(),
            scratch: None,
        }
    }
}

/// Physical memory (Linux: `MemTotal` of `/proc/meminfo`), where known.
pub fn physical_memory() -> Option<u64> {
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

/// The default [`BuildOptions::ram_budget`]: half of physical memory, where
/// it is known (`None` elsewhere: no bound). A build that fits in memory
/// within it runs in memory, as fast as unbounded; a larger one streams.
pub fn default_ram_budget() -> Option<u64> {
    physical_memory().map(|m| m / 2)
}

/// What a build did.
#[derive(Clone, Debug, Default)]
#[cfg_attr(feature = "serde", derive(serde::Serialize))]
pub struct BuildReport {
    pub triangles: u64,
    pub blocks: u32,
    pub references: u64,
    /// Block nodes plus top-level nodes.
    pub nodes: u64,
    pub sah: f64,
    pub file_bytes: u64,
    pub peak_gpu_bytes: u64,
    /// Bytes of the blocks' triangles spilled to scratch
    /// ([`BuildOptions::ram_budget`]); 0 when they stayed in memory.
    pub spilled_bytes: u64,
    /// Sorted runs of the RAM-bounded blocking ([`super::external`]): 1
    /// when the sort ran in memory.
    pub sort_runs: u32,
    /// Bytes of the sorted runs spilled to scratch (0 when they were not).
    pub run_bytes: u64,
    /// Blocks built at once: a worker per core on the CPU backend; on the
    /// GPU two when the budget holds two blocks' working sets, else one.
    pub workers: u32,
    pub seconds: BuildSeconds,
}

/// Seconds per phase. `sbvh` is the blocks' build times summed (on the
/// CPU backend blocks build on every core at once, so it can pass the wall
/// time); `write` runs on its own thread, overlapping `sbvh`;
/// `build_write` is the wall time of the two together. `total` is wall
/// time.
#[derive(Clone, Copy, Debug, Default)]
#[cfg_attr(feature = "serde", derive(serde::Serialize))]
pub struct BuildSeconds {
    pub bounds: f64,
    pub morton: f64,
    pub sort: f64,
    pub blocking: f64,
    pub distribute: f64,
    pub sbvh: f64,
    pub top: f64,
    pub write: f64,
    pub build_write: f64,
    pub total: f64,
}

/// Bytes a triangle takes in the in-memory blocking at its peak: keys and
/// ids (12), the radix sort's second copy (12), the cut's boxes by id
/// (24) and the reordered keys and ids (12), rounded up.
pub const IN_MEMORY_BLOCKING_BYTES: u64 = 64;

/// Whether the build streams its blocking ([`external`]): the SAH cut, and
/// a RAM budget that the in-memory blocking of `n` triangles would take
/// more than half of.
fn external_applies(options: &BuildOptions, n: u64) -> bool {
    options.blocks.cut == super::cut::Cut::Sah
        && options.ram_budget.is_some_and(|b| n.saturating_mul(IN_MEMORY_BLOCKING_BYTES) > b / 2)
}

impl BuildSeconds {
    /// The blocking stages' seconds, from either blocking.
    fn take_stages(&mut self, st: &super::StageSeconds) {
        (self.bounds, self.morton, self.sort, self.blocking) = (st.bounds, st.morton, st.sort, st.blocking);
    }
}

/// Builds `source` into the `.mlbvh` file `out`.
///
/// ```
/// use mlbvh::Device; use mlbvh::builder::file::{build_file, BuildOptions};
/// let scene = mlbvh::scene::synthetic::Soup::new(20_000, 3);
/// let out = std::env::temp_dir().join("doc-example.mlbvh");
/// // Blocks sized for a 64 MiB GPU, built on the CPU.
/// let report = build_file(&Device::cpu(64 << 20), &scene, &BuildOptions::default(), &out, &mlbvh::NoProgress)?;
/// assert_eq!(report.triangles, 20_000);
/// mlbvh::format::MlbvhFile::open(&out)?.verify()?;
/// # std::fs::remove_file(out).ok();
/// # Ok::<(), mlbvh::Error>(())
/// ```
pub fn build_file(
    device: &Device,
    source: &dyn TriangleSource,
    options: &BuildOptions,
    out: &Path,
    progress: &dyn Progress,
) -> Result<BuildReport> {
    let t0 = Instant::now();
    let o = &options.sbvh;
    o.check(device.gpu().is_some())?;
    if source.is_empty() {
        return Err(Error::EmptyScene {
            name: out.display().to_string(),
            input: 0,
            non_finite: 0,
            degenerate: 0,
        });
    }
    // Open the output first: an unwritable path fails before any work.
    let mut writer = Writer::create(out)?;
    let scratch = match (&options.scratch, out.file_name()) {
        (Some(dir), Some(name)) => dir.join(name),
        _ => out.to_path_buf(),
    };
    let mut s = BuildSeconds::default();
    let (blocks, triangles, input, runs, run_bytes) = if external_applies(options, source.len()) {
        let cap = super::block_capacity(device, &options.blocks.working_set)?;
        let budget = options.ram_budget.unwrap_or(u64::MAX);
        let e = external::block(device, source, cap, budget, &scratch, progress)?;
        s.take_stages(&e.seconds);
        s.distribute = e.distribute;
        (e.blocks, e.triangles, Input::Spilled(e.spilled), e.runs, e.run_bytes)
    } else {
        let blocked = block_scene_with(device, source, &options.blocks, progress)?;
        s.take_stages(&blocked.seconds);
        let t = Instant::now();
        let in_memory = (blocked.ids.len() as u64).saturating_mul(distribute::RECORD_BYTES);
        let source = &super::Reporting { source, stage: "distribute", progress };
        let input = if options.ram_budget.is_some_and(|b| in_memory > b / 2) {
            Input::Spilled(distribute::spill(&blocked, source, crate::format::AtomicFile::create(&scratch)?)?)
        } else {
            let d = distribute::run(&blocked, source)?;
            Input::Memory(d.tris.into_iter().zip(d.ids).map(std::sync::Mutex::new).collect(), d.max_id)
        };
        s.distribute = t.elapsed().as_secs_f64();
        let triangles = blocked.ids.len() as u64;
        (blocked.blocking.blocks, triangles, input, 1, 0)
    };
    let nblocks = blocks.len();
    writer.reserve(nblocks as u32)?;
    let max_id = input.max_id();

    // Blocks build on `workers` threads (the CPU backend: one per core,
    // each block's levels also on rayon's pool; the GPU: see
    // `gpu_workers`), and a writer thread writes them in block order as
    // they finish.
    let t = Instant::now();
    let workers = match device {
        Device::Cpu { .. } => std::thread::available_parallelism().map_or(1, |n| n.get()).min(nblocks),
        Device::Gpu(g) => {
            let largest = blocks.iter().map(|b| b.len).max().unwrap_or(0);
            gpu_workers(&options.blocks.working_set, largest, g.budget().limit()).min(nblocks)
        }
    };
    let queue = BlockQueue::new(nblocks, 2 * workers);
    let (done_tx, done_rx) = std::sync::mpsc::channel::<(usize, Result<sbvh::BlockTree>, f64)>();
    let (tx, rx) = std::sync::mpsc::sync_channel::<sbvh::BlockTree>(1);
    let mut roots = Vec::with_capacity(nblocks);
    let mut sums = Vec::with_capacity(nblocks);
    let mut nodes = 0u64;
    let mut refs = 0u64;
    let mut build_secs = 0.0;
    let written = std::thread::scope(|scope| -> Result<(Writer, f64)> {
        let w = scope.spawn(move || -> Result<(Writer, f64)> {
            let mut busy = 0.0;
            for tree in rx {
                let t = Instant::now();
                writer.add_block(&tree.nodes, &tree.tris)?;
                busy += t.elapsed().as_secs_f64();
            }
            Ok((writer, busy))
        });
        for _ in 0..workers {
            let (queue, input, done_tx) = (&queue, &input, done_tx.clone());
            scope.spawn(move || {
                let mut ws = sbvh::Workspace::default();
                while let Some(b) = queue.claim() {
                    let tb = Instant::now();
                    let tree =
                        input.take(b).and_then(|(tris, ids)| sbvh::build_in(&mut ws, device, &tris, &ids, o));
                    if done_tx.send((b, tree, tb.elapsed().as_secs_f64())).is_err() {
                        break;
                    }
                }
            });
        }
        drop(done_tx);
        // Finished blocks, released to the writer in block order.
        let mut pending = std::collections::BTreeMap::new();
        let mut next = 0usize;
        let (mut failed, mut writer_gone) = (None, false);
        for (b, tree, secs) in &done_rx {
            build_secs += secs;
            pending.insert(b, tree);
            while let Some(tree) = pending.remove(&next) {
                let tree = match tree {
                    Ok(tree) => tree,
                    Err(e) => {
                        failed = Some(e);
                        break;
                    }
                };
                roots.push(tree.nodes.first().map_or(Aabb::EMPTY, |n| n.aabb()));
                sums.push(bvh::sah_sums(&tree.nodes));
                nodes += tree.nodes.len() as u64;
                refs += tree.tris.len() as u64;
                next += 1;
                progress.update("sbvh", next as u64, nblocks as u64);
                // A closed channel: the writer failed, and says why below.
                if tx.send(tree).is_err() {
                    writer_gone = true;
                    break;
                }
                queue.release(next);
            }
            if failed.is_some() || writer_gone {
                break;
            }
        }
        queue.stop();
        drop(tx);
        let written = w.join().map_err(|_| Error::Internal {
            stage: "write",
            what: format!("{}: the writer thread panicked", out.display()),
        })?;
        match failed {
            Some(e) => Err(e),
            None => written,
        }
    });
    // The scratch file (if any) goes now, whatever happened.
    let spilled_bytes = input.spilled_bytes();
    drop(input);
    let (writer, write_secs) = written?;
    s.sbvh = build_secs;
    s.write = write_secs;
    s.build_write = t.elapsed().as_secs_f64();

    let t = Instant::now();
    let top_nodes = top::build(device, &roots, options.top)?;
    s.top = t.elapsed().as_secs_f64();
    let sah = format::mlbvh_sah(&top_nodes, &sums);
    let scene = top_nodes.first().map_or(Aabb::EMPTY, |n| n.aabb());
    let header = Header {
        input_triangles: source.input_triangles().max(max_id as u64 + 1),
        triangles,
        flags: if refs > triangles { format::FLAG_SPATIAL_SPLITS } else { 0 },
        scene_min: scene.min.to_array(),
        scene_max: scene.max.to_array(),
        sah,
        leaf_size: o.max_leaf,
        split_budget: o.split_budget,
        gpu_budget: device.budget(),
        ..bytemuck::Zeroable::zeroed()
    };
    let file_bytes = writer.finish(&top_nodes, header)?;
    s.total = t0.elapsed().as_secs_f64();
    Ok(BuildReport {
        triangles,
        blocks: nblocks as u32,
        references: refs,
        nodes: nodes + top_nodes.len() as u64,
        sah,
        file_bytes,
        peak_gpu_bytes: device.gpu().map_or(0, |g| g.budget().peak()),
        workers: workers as u32,
        spilled_bytes,
        sort_runs: runs as u32,
        run_bytes,
        seconds: s,
    })
}

/// The blocks' triangles for the build workers: in memory, each block's
/// taken once, or spilled, each block's read back once.
enum Input {
    Memory(Vec<std::sync::Mutex<(Vec<crate::scene::Triangle>, Vec<u32>)>>, u32),
    Spilled(distribute::Spilled),
}

impl Input {
    fn take(&self, b: usize) -> Result<(Vec<crate::scene::Triangle>, Vec<u32>)> {
        match self {
            Input::Memory(slots, _) => {
                Ok(std::mem::take(&mut *slots[b].lock().unwrap_or_else(|e| e.into_inner())))
            }
            Input::Spilled(s) => s.read(b),
        }
    }
    fn max_id(&self) -> u32 {
        match self {
            Input::Memory(_, m) => *m,
            Input::Spilled(s) => s.max_id,
        }
    }
    /// Bytes spilled to scratch.
    fn spilled_bytes(&self) -> u64 {
        match self {
            Input::Memory(..) => 0,
            Input::Spilled(s) => s.bytes(),
        }
    }
}

/// GPU build workers: two when the budget holds the working sets of two of
/// the largest block at once, else one. With two, one block's upload, its
/// host-side preparation and its read-back overlap the other's passes
/// (the paper's pipelining: block k+1 is uploaded while block k builds);
/// the GPU runs their submissions in turn. Each block's tree is the same
/// either way.
fn gpu_workers(ws: &super::blocks::WorkingSet, largest: u64, budget: u64) -> usize {
    if ws.bytes(largest, budget).saturating_mul(2) <= budget { 2 } else { 1 }
}

/// Hands out block indices in order to the build workers, at most
/// `window` ahead of the last block released to the writer, so finished
/// trees waiting for an earlier one stay few.
struct BlockQueue {
    state: std::sync::Mutex<QueueState>,
    moved: std::sync::Condvar,
    blocks: usize,
    window: usize,
}

struct QueueState {
    next: usize,
    released: usize,
    stopped: bool,
}

impl BlockQueue {
    fn new(blocks: usize, window: usize) -> BlockQueue {
        BlockQueue {
            state: std::sync::Mutex::new(QueueState { next: 0, released: 0, stopped: false }),
            moved: std::sync::Condvar::new(),
            blocks,
            window: window.max(1),
        }
    }
    fn lock(&self) -> std::sync::MutexGuard<'_, QueueState> {
        self.state.lock().unwrap_or_else(|e| e.into_inner())
    }
    /// The next block to build; `None` when all are handed out or the
    /// build stopped.
    fn claim(&self) -> Option<usize> {
        let mut s = self.lock();
        loop {
            if s.stopped || s.next >= self.blocks {
                return None;
            }
            if s.next < s.released + self.window {
                s.next += 1;
                return Some(s.next - 1);
            }
            s = self.moved.wait(s).unwrap_or_else(|e| e.into_inner());
        }
    }
    /// Blocks before `upto` have gone to the writer.
    fn release(&self, upto: usize) {
        self.lock().released = upto;
        self.moved.notify_all();
    }
    /// No more blocks are handed out (done, or a block or the writer failed).
    fn stop(&self) {
        self.lock().stopped = true;
        self.moved.notify_all();
    }
}
