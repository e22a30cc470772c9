//! The blocking within a RAM budget (a build under
//! `BuildOptions::ram_budget` where the in-memory blocking would not
//! fit): the same stages as [`super::block_scene`], on the same device,
//! with nothing that grows with the scene held in memory, and the same
//! blocks, each block's triangles in the same order.
//!
//! 1. Bounds: one pass over the source ([`bounds::cpu`] or
//!    [`bounds::gpu`]).
//! 2. Morton codes in runs: a second pass fills a run (half the budget
//!    left beside the pass's own memory) with (key, triangle, id) records,
//!    48 bytes each, and sorts it by (key, id): on the CPU in place, on
//!    the GPU by the in-memory build's Morton and segmented sort stages
//!    over the run's triangles (100 host bytes a triangle while it runs);
//!    a full run is spilled to a scratch file.
//! 3. A k-way merge of the runs from disk gives the sorted triangles as a
//!    stream: a first one the histogram of adjacent keys' shared prefixes
//!    (the cut's [`UnitRule`]), a second the units' boxes ([`cut::Units`],
//!    about [`cut::MAX_UNITS`] at most), and the SAH cut
//!    ([`cut::sah_units`]) runs on them in memory, as it does for an
//!    in-memory build.
//! 4. A third merge streams the sorted triangles again, each to its
//!    block's range of the blocks' scratch file ([`Spilled`],
//!    each block read back whole by its SBVH worker).
//!
//! A scene that fits one run never touches the runs' scratch file.
//! Order is (key, id), as the in-memory radix sort's (stable, ids
//! ascending in input order), so both paths see the same sequence.

use super::cut::{self, UnitRule, Units, UnitsBuilder};
use super::distribute::{SpillWriter, Spilled};
use super::morton::{self, Quantizer};
use super::{GpuPlan, StageSeconds, blocks::Block, bounds, sort};
use crate::device::Device;
use crate::error::{Error, Result};
use crate::format::AtomicFile;
use crate::gpu::GpuContext;
use crate::progress::Progress;
use crate::scene::{Triangle, TriangleSource};
use rayon::prelude::*;
use std::cmp::Reverse;
use std::collections::BinaryHeap;
use std::io::{Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// A triangle with its sort key and id, as a run holds it.
#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
struct Keyed {
    key: u64,
    v: [[f32; 3]; 3],
    id: u32,
}
/// Bytes of one record of a sorted run.
pub const RUN_RECORD_BYTES: u64 = size_of::<Keyed>() as u64;
const _: () = assert!(RUN_RECORD_BYTES == 48);

/// Smallest run buffer, whatever the budget (part of the build's fixed
/// overhead): below it the merge's fan-in would grow past any use.
const MIN_RUN_BYTES: u64 = 4 << 20;
/// Read buffer of one run during a merge: at least this, at most
/// [`MAX_READ_BYTES`], a quarter of the budget over all runs.
const MIN_READ_BYTES: u64 = 64 << 10;
const MAX_READ_BYTES: u64 = 4 << 20;
/// Most runs one merge reads at once (files open and read buffers).
const MAX_FAN_IN: usize = 256;

/// What the RAM-bounded blocking gives the build.
pub(crate) struct External {
    pub blocks: Vec<Block>,
    /// Every block's triangles, in a scratch file.
    pub spilled: Spilled,
    pub triangles: u64,
    /// Sorted runs (1: the scene fit one run, and nothing was spilled for
    /// the sort).
    pub runs: usize,
    /// Bytes of the runs' scratch file (0 for one run).
    pub run_bytes: u64,
    pub seconds: StageSeconds,
    /// Seconds of the pass that spilled the blocks' triangles.
    pub distribute: f64,
}

/// Host bytes a triangle of a run takes while the GPU sorts it: the
/// uploaded triangle and id (40), the sorted keys and ids read back and
/// their merge across GPU segments (24), and its record (48).
const GPU_RUN_BYTES: u64 = 112;

/// Triangles of a run within `room` bytes (the RAM budget less what a
/// pass over the source holds, [`TriangleSource::pass_bytes`]): half of
/// it, leaving a margin for what the sort and the allocator keep, at
/// `bytes` a triangle (a record, or [`GPU_RUN_BYTES`]).
fn run_len(room: u64, bytes: u64) -> u64 {
    (room / 2).max(MIN_RUN_BYTES) / bytes
}

/// Where the runs' keys are computed and sorted: on the CPU, or, on the
/// GPU backend, by the Morton and sort stages of an in-memory build
/// ([`morton::gpu_into`], [`super::sort`]), a run at a time.
enum Sorter<'a> {
    Cpu,
    Gpu(&'a GpuContext, GpuPlan),
}

impl Sorter<'_> {
    /// Triangles of one run in `room` bytes.
    fn run_len(&self, room: u64) -> u64 {
        match self {
            Sorter::Cpu => run_len(room, RUN_RECORD_BYTES),
            Sorter::Gpu(..) => run_len(room, GPU_RUN_BYTES),
        }
    }

    /// The records of a run of consecutive source triangles (ids
    /// ascending), in (key, id) order: `buf` on the CPU, sorted in place;
    /// on the GPU, `tris` and `ids` keyed and sorted there.
    fn sort(&self, q: &Quantizer, buf: &mut Vec<Keyed>, tris: &[Triangle], ids: &[u32]) -> Result<()> {
        match self {
            Sorter::Cpu => {
                buf.par_sort_unstable_by_key(|r| (r.key, r.id));
                Ok(())
            }
            Sorter::Gpu(ctx, plan) => {
                let run = HostRun { tris, ids };
                let mut seg = sort::Segments::new(ctx, plan.segment, run.len(), &crate::NoProgress);
                morton::gpu_into(ctx, &run, q, plan, &mut seg, &crate::NoProgress)?;
                let sorted = seg.finish()?;
                let lost = || Error::Internal {
                    stage: "sort",
                    what: "the GPU sort gave back other ids than the run's".into(),
                };
                if sorted.ids.len() != tris.len() {
                    return Err(lost());
                }
                // Ids ascend in a run (the source's order), so each is
                // found by search; one that is not is the sort's bug.
                let found: Option<Vec<Keyed>> = sorted
                    .keys
                    .par_iter()
                    .zip(&sorted.ids)
                    .map(|(&key, &id)| ids.binary_search(&id).ok().map(|i| Keyed { key, v: tris[i].v, id }))
                    .collect();
                *buf = found.ok_or_else(lost)?;
                Ok(())
            }
        }
    }
}

/// A run's triangles as a source for the GPU stages.
struct HostRun<'a> {
    tris: &'a [Triangle],
    ids: &'a [u32],
}

impl TriangleSource for HostRun<'_> {
    fn len(&self) -> u64 {
        self.tris.len() as u64
    }
    fn for_each_chunk(&self, f: &mut dyn FnMut(crate::scene::Chunk<'_>) -> Result<()>) -> Result<()> {
        let n = crate::scene::CHUNK_TRIANGLES;
        for (triangles, ids) in self.tris.chunks(n).zip(self.ids.chunks(n)) {
            f(crate::scene::Chunk { triangles, ids })?;
        }
        Ok(())
    }
}

/// The RAM-bounded blocking of `source` into blocks of at most `cap`
/// triangles: runs and blocks spilled to scratch files named as
/// temporaries of `scratch` (removed when the build ends, however it
/// ends).
pub(crate) fn block(
    device: &Device,
    source: &dyn TriangleSource,
    cap: u64,
    ram_budget: u64,
    scratch: &Path,
    progress: &dyn Progress,
) -> Result<External> {
    let mut s = StageSeconds::default();
    let n = source.len();
    let held = source.pass_bytes();
    if held >= ram_budget {
        return Err(Error::InvalidOption {
            name: "RAM budget",
            what: format!(
                "{ram_budget} bytes does not hold the {held} a pass over the scene takes (its vertex arrays and chunks in flight); give more"
            ),
        });
    }
    let room = ram_budget - held;
    let t = Instant::now();
    let reporting = super::Reporting { source, stage: "bounds", progress };
    let (bounds, sorter) = match device {
        Device::Cpu { .. } => (bounds::cpu(&reporting)?, Sorter::Cpu),
        Device::Gpu(ctx) => {
            let plan = GpuPlan::new(ctx);
            (bounds::gpu(ctx, &reporting, &plan, progress)?, Sorter::Gpu(ctx, plan))
        }
    };
    s.bounds = t.elapsed().as_secs_f64();

    let t = Instant::now();
    let runs = Runs::write(source, &Quantizer::new(&bounds), &sorter, room, scratch, progress)?;
    s.morton = t.elapsed().as_secs_f64();
    if runs.total != n {
        return Err(changed(n, runs.total));
    }

    // The units' rule from the first merge, their boxes from the second.
    let t = Instant::now();
    // At most a quarter of the budget in read buffers of at least
    // MIN_READ_BYTES: more runs are merged into fewer first.
    let fan_in = (ram_budget / 4 / MIN_READ_BYTES).clamp(2, MAX_FAN_IN as u64) as usize;
    let read_bytes = (ram_budget / 4 / runs.count().min(fan_in) as u64).clamp(MIN_READ_BYTES, MAX_READ_BYTES);
    let runs = runs.narrow(fan_in, read_bytes, scratch)?;
    progress.update("sort", 0, 2 * n);
    let mut hist = [0u64; 65];
    let mut prev: Option<u64> = None;
    let mut p = 0u64;
    runs.merge(read_bytes, &mut |r| {
        if let Some(k) = prev {
            hist[cut::key_prefix(k, r.key) as usize] += 1;
        }
        prev = Some(r.key);
        p += 1;
        if p.is_multiple_of(1 << 20) {
            progress.update("sort", p, 2 * n);
        }
        Ok(())
    })?;
    let mut gather = UnitsBuilder::new(UnitRule::new(&hist, n));
    let mut p = 0u64;
    runs.merge(read_bytes, &mut |r| {
        gather.push(r.key, cut::triangle_box(&Triangle { v: r.v }));
        p += 1;
        if p.is_multiple_of(1 << 20) {
            progress.update("sort", n + p, 2 * n);
        }
        Ok(())
    })?;
    let units = gather.finish();
    s.sort = t.elapsed().as_secs_f64();

    let t = Instant::now();
    progress.update(super::blocks::STAGE, 0, n);
    let unit_cut = cut::sah_units(&units, cap);
    let Units { boxes, starts } = units;
    drop(boxes);
    // Where each unit's first triangle goes in block order.
    let mut dest = vec![0u64; unit_cut.perm.len()];
    let mut at = 0u64;
    for &u in &unit_cut.perm {
        dest[u as usize] = at;
        at += starts[u as usize + 1] - starts[u as usize];
    }
    let blocks = unit_cut.blocks;
    drop(unit_cut.perm);
    progress.update(super::blocks::STAGE, n, n);
    s.blocking = t.elapsed().as_secs_f64();

    // Each triangle to its block's range, from the third merge.
    let t = Instant::now();
    let lens: Vec<u64> = blocks.iter().map(|b| b.len).collect();
    let mut w = SpillWriter::new(AtomicFile::create(scratch)?, lens);
    let (mut p, mut max_id, mut u) = (0u64, 0u32, 0usize);
    progress.update("distribute", 0, n);
    runs.merge(read_bytes, &mut |r| {
        while p == starts[u + 1] {
            u += 1;
        }
        let pos = dest[u] + (p - starts[u]);
        let b = blocks.partition_point(|b| b.start + b.len <= pos);
        w.push(b, &Triangle { v: r.v }, r.id)?;
        max_id = max_id.max(r.id);
        p += 1;
        if p.is_multiple_of(1 << 20) {
            progress.update("distribute", p, n);
        }
        Ok(())
    })?;
    // Each block's records came in Morton order; the SBVH takes them by id,
    // as an in-memory build hands them over.
    let spilled = w.finish(max_id, true)?;
    let distribute = t.elapsed().as_secs_f64();
    Ok(External {
        blocks,
        spilled,
        triangles: n,
        runs: runs.count(),
        run_bytes: runs.file_bytes(),
        seconds: s,
        distribute,
    })
}

fn changed(counted: u64, now: u64) -> Error {
    Error::Internal {
        stage: "sort",
        what: format!("the source gave {now} triangles on this pass, {counted} when counted"),
    }
}

/// The sorted runs: one in memory, or several in a scratch file.
struct Runs {
    /// The only run, when everything fit one.
    memory: Option<Vec<Keyed>>,
    file: Option<AtomicFile>,
    path: PathBuf,
    /// Each spilled run's first record and length.
    spans: Vec<(u64, u64)>,
    total: u64,
}

impl Runs {
    /// One pass over `source`: records in runs that fit `room` bytes,
    /// each sorted by `sorter` and, when there is more than one, spilled.
    fn write(
        source: &dyn TriangleSource,
        q: &Quantizer,
        sorter: &Sorter<'_>,
        room: u64,
        scratch: &Path,
        progress: &dyn Progress,
    ) -> Result<Runs> {
        let n = source.len();
        let per_run = sorter.run_len(room).max(1) as usize;
        let gpu = matches!(sorter, Sorter::Gpu(..));
        let mut buf: Vec<Keyed> = Vec::with_capacity(if gpu { 0 } else { per_run.min(n as usize) });
        // The GPU's run: its triangles and ids as the source gave them.
        let (mut tris, mut ids): (Vec<Triangle>, Vec<u32>) = (Vec::new(), Vec::new());
        if gpu {
            tris.reserve_exact(per_run.min(n as usize));
            ids.reserve_exact(per_run.min(n as usize));
        }
        let mut runs =
            Runs { memory: None, file: None, path: scratch.to_path_buf(), spans: Vec::new(), total: 0 };
        let mut held = 0usize;
        progress.update("morton", 0, n);
        source.for_each_chunk(&mut |c| {
            let (mut ct, mut ci) = (c.triangles, c.ids);
            while !ct.is_empty() {
                // A full run is spilled when more comes, so a scene that
                // fills exactly one stays in memory.
                if held == per_run {
                    sorter.sort(q, &mut buf, &tris, &ids)?;
                    runs.spill(&mut buf)?;
                    held = 0;
                    tris.clear();
                    ids.clear();
                }
                let take = (per_run - held).min(ct.len());
                if gpu {
                    tris.extend_from_slice(&ct[..take]);
                    ids.extend_from_slice(&ci[..take]);
                } else {
                    buf.par_extend(ct[..take].par_iter().zip(&ci[..take]).map(|(t, &id)| Keyed {
                        key: q.key(t),
                        v: t.v,
                        id,
                    }));
                }
                held += take;
                (ct, ci) = (&ct[take..], &ci[take..]);
            }
            progress.update("morton", runs.total + held as u64, n);
            Ok(())
        })?;
        if held > 0 || runs.spans.is_empty() {
            sorter.sort(q, &mut buf, &tris, &ids)?;
        }
        drop((tris, ids));
        if runs.spans.is_empty() {
            runs.total = buf.len() as u64;
            runs.memory = Some(buf);
        } else if !buf.is_empty() {
            runs.spill(&mut buf)?;
        }
        Ok(runs)
    }

    /// Appends the sorted `buf` to the scratch file as a run.
    fn spill(&mut self, buf: &mut Vec<Keyed>) -> Result<()> {
        let start = self.total;
        self.append(buf)?;
        self.spans.push((start, self.total - start));
        Ok(())
    }

    /// Appends `buf` to the scratch file (made on the first call), and
    /// empties it.
    fn append(&mut self, buf: &mut Vec<Keyed>) -> Result<()> {
        if self.file.is_none() {
            let f = AtomicFile::create(&self.path)?;
            self.path = f.temp_path().to_path_buf();
            self.file = Some(f);
        }
        let Some(f) = self.file.as_mut() else { return Ok(()) };
        f.write_all(bytemuck::cast_slice(buf)).map_err(|e| Error::io(&self.path, e))?;
        self.total += buf.len() as u64;
        buf.clear();
        Ok(())
    }

    /// Merges groups of `fan_in` runs into longer runs in a new scratch
    /// file (named after `scratch`) until at most `fan_in` are left, so a
    /// merge opens a bounded number of files and read buffers whatever
    /// the scene size.
    fn narrow(self, fan_in: usize, read_bytes: u64, scratch: &Path) -> Result<Runs> {
        let fan_in = fan_in.max(2);
        let mut runs = self;
        while runs.spans.len() > fan_in {
            let mut next =
                Runs { memory: None, file: None, path: scratch.to_path_buf(), spans: Vec::new(), total: 0 };
            let per = (read_bytes / RUN_RECORD_BYTES).max(1) as usize;
            let mut buf = Vec::with_capacity(per);
            for group in runs.spans.chunks(fan_in) {
                let start = next.total + buf.len() as u64;
                runs.merge_spans(group, read_bytes, &mut |r| {
                    buf.push(*r);
                    if buf.len() == per {
                        next.append(&mut buf)?;
                    }
                    Ok(())
                })?;
                next.append(&mut buf)?;
                next.spans.push((start, next.total - start));
            }
            // The old runs' file goes as they drop.
            runs = next;
        }
        Ok(runs)
    }

    fn count(&self) -> usize {
        self.spans.len().max(1)
    }

    fn file_bytes(&self) -> u64 {
        if self.file.is_some() { self.total * RUN_RECORD_BYTES } else { 0 }
    }

    /// Calls `f` with every record in (key, id) order: a k-way merge of
    /// the spilled runs, each read through `read_bytes` of buffer.
    fn merge(&self, read_bytes: u64, f: &mut dyn FnMut(&Keyed) -> Result<()>) -> Result<()> {
        if let Some(m) = &self.memory {
            return m.iter().try_for_each(f);
        }
        // The runs were written straight to the file (no buffer), so
        // other handles see them.
        if self.file.is_none() {
            return Ok(());
        }
        self.merge_spans(&self.spans, read_bytes, f)
    }

    /// [`Runs::merge`] of the spilled runs `spans`.
    fn merge_spans(
        &self,
        spans: &[(u64, u64)],
        read_bytes: u64,
        f: &mut dyn FnMut(&Keyed) -> Result<()>,
    ) -> Result<()> {
        let per = (read_bytes / RUN_RECORD_BYTES).max(1) as usize;
        let want: u64 = spans.iter().map(|s| s.1).sum();
        let mut readers = spans
            .iter()
            .map(|&(start, len)| RunReader::open(&self.path, start, len, per))
            .collect::<Result<Vec<_>>>()?;
        let mut heap = BinaryHeap::with_capacity(readers.len());
        for (i, r) in readers.iter_mut().enumerate() {
            if let Some(h) = r.head()? {
                heap.push(Reverse((h.key, h.id, i)));
            }
        }
        let mut seen = 0u64;
        while let Some(Reverse((_, _, i))) = heap.pop() {
            let r = &mut readers[i];
            let rec = r.take();
            f(&rec)?;
            seen += 1;
            // This run's records below the next head go without the heap.
            let limit = heap.peek().map(|Reverse((k, id, _))| (*k, *id));
            loop {
                match r.head()? {
                    Some(h) if limit.is_none_or(|l| (h.key, h.id) < l) => {
                        let rec = r.take();
                        f(&rec)?;
                        seen += 1;
                    }
                    Some(h) => {
                        heap.push(Reverse((h.key, h.id, i)));
                        break;
                    }
                    None => break,
                }
            }
        }
        if seen != want {
            return Err(Error::Internal {
                stage: "sort",
                what: format!("{}: the runs gave {seen} of {want} records", self.path.display()),
            });
        }
        Ok(())
    }
}

/// One spilled run read in pieces through its own handle.
struct RunReader {
    file: std::fs::File,
    path: PathBuf,
    /// Records of the run not yet read from the file.
    left: u64,
    buf: Vec<Keyed>,
    at: usize,
    per: usize,
}

impl RunReader {
    fn open(path: &Path, start: u64, len: u64, per: usize) -> Result<RunReader> {
        let io = |e| Error::io(path, e);
        let mut file = std::fs::File::open(path).map_err(io)?;
        file.seek(SeekFrom::Start(start * RUN_RECORD_BYTES)).map_err(io)?;
        Ok(RunReader { file, path: path.to_path_buf(), left: len, buf: Vec::new(), at: 0, per })
    }

    /// The run's next record, reading the next piece when the buffer is
    /// used up; `None` at its end.
    fn head(&mut self) -> Result<Option<Keyed>> {
        if self.at == self.buf.len() {
            if self.left == 0 {
                return Ok(None);
            }
            let n = (self.per as u64).min(self.left) as usize;
            self.buf.resize(n, bytemuck::Zeroable::zeroed());
            self.file
                .read_exact(bytemuck::cast_slice_mut(&mut self.buf))
                .map_err(|e| Error::io(&self.path, e))?;
            self.left -= n as u64;
            self.at = 0;
        }
        Ok(Some(self.buf[self.at]))
    }

    fn take(&mut self) -> Keyed {
        self.at += 1;
        self.buf[self.at - 1]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::synthetic::Soup;

    /// Several spilled runs merge into the one order an in-memory sort
    /// gives.
    #[test]
    fn runs_merge_in_key_id_order() {
        let soup = Soup::new(600_000, 9);
        let dir = std::env::temp_dir().join(format!("mlbvh-runs-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let q = Quantizer::new(&bounds::cpu(&soup).unwrap());
        let (mut keys, mut ids) = super::super::morton::cpu(&soup, &q).unwrap();
        super::super::sort::cpu(&mut keys, &mut ids);
        let want: Vec<(u64, u32)> = keys.into_iter().zip(ids).collect();
        let merged = |runs: &Runs| {
            let mut got = Vec::new();
            runs.merge(4096, &mut |r| {
                got.push((r.key, r.id));
                Ok(())
            })
            .unwrap();
            got
        };
        {
            // Runs of 87,381 records: the smallest.
            let path = dir.join("x.mlbvh");
            let runs = Runs::write(&soup, &q, &Sorter::Cpu, 0, &path, &crate::NoProgress).unwrap();
            assert_eq!(runs.count(), 7);
            assert!(merged(&runs) == want);
            // Merged three at a time into three longer runs, then those.
            let runs = runs.narrow(3, 4096, &path).unwrap();
            assert_eq!(runs.count(), 3);
            assert!(merged(&runs) == want);
            assert_eq!(std::fs::read_dir(&dir).unwrap().count(), 1, "the first runs' file is gone");
        }
        // The runs' file went with them.
        assert_eq!(std::fs::read_dir(&dir).unwrap().count(), 0);
        // A scene that fills exactly one run stays in memory.
        let one = Soup::new(run_len(0, RUN_RECORD_BYTES), 9);
        let runs = Runs::write(&one, &q, &Sorter::Cpu, 0, &dir.join("y.mlbvh"), &crate::NoProgress).unwrap();
        assert_eq!((runs.count(), runs.file_bytes()), (1, 0));
        assert_eq!(std::fs::read_dir(&dir).unwrap().count(), 0);
        std::fs::remove_dir_all(dir).ok();
    }
}
