//! The CPU twin of the two-phase tracer (see [`super`]): the CPU backend
//! and the oracle for the GPU passes.

use super::{Hit, Query, Ray, Record, TraceStats, ray_box, ray_triangle};
use crate::error::{Error, Result};
use crate::format::{BlockData, MlbvhFile};
use glam::Vec3;
use std::collections::{HashMap, VecDeque};
use std::sync::Arc;
use std::time::Instant;

/// Options of [`trace`].
#[derive(Clone, Copy, Debug)]
pub struct TraceOptions {
    pub query: Query,
    /// Bytes of blocks held in RAM at once (an LRU cache).
    pub ram_budget: u64,
    /// Rays traced together; their records are held at once (16 B each).
    pub batch: usize,
}

impl Default for TraceOptions {
    fn default() -> Self {
        TraceOptions { query: Query::Closest, ram_budget: 1 << 30, batch: 1 << 20 }
    }
}

/// An LRU cache of blocks within a byte budget.
pub(crate) struct BlockCache<'f> {
    file: &'f MlbvhFile,
    budget: u64,
    held: u64,
    blocks: HashMap<u32, Arc<BlockData>>,
    order: VecDeque<u32>,
    reads: u64,
    bytes_read: u64,
}

impl<'f> BlockCache<'f> {
    pub(crate) fn new(file: &'f MlbvhFile, budget: u64) -> Self {
        BlockCache { file, budget, held: 0, blocks: HashMap::new(), order: VecDeque::new(), reads: 0, bytes_read: 0 }
    }
    pub(crate) fn stats(&self) -> (u64, u64) {
        (self.reads, self.bytes_read)
    }
    pub(crate) fn get(&mut self, b: u32) -> Result<Arc<BlockData>> {
        if let Some(d) = self.blocks.get(&b) {
            let d = d.clone();
            self.order.retain(|&x| x != b);
            self.order.push_back(b);
            return Ok(d);
        }
        let len = self.file.blocks()[b as usize].length;
        while self.held + len > self.budget {
            let Some(old) = self.order.pop_front() else { break };
            self.blocks.remove(&old);
            self.held -= self.file.blocks()[old as usize].length;
        }
        let d = Arc::new(self.file.read_block(b)?);
        self.reads += 1;
        self.bytes_read += len;
        self.held += len;
        self.blocks.insert(b, d.clone());
        self.order.push_back(b);
        Ok(d)
    }
}

/// Traces `rays` through `file` on the CPU. Invalid rays (non-finite,
/// zero direction, bad interval) are misses, counted in the stats.
///
/// ```
/// use mlbvh::build::{Device, NoProgress, file::{build_file, BuildOptions}};
/// use mlbvh::trace::{Ray, cpu::{trace, TraceOptions}};
/// let scene = mlbvh::scene::synthetic::Soup::new(5_000, 2);
/// let path = std::env::temp_dir().join("trace-doc.mlbvh");
/// build_file(&Device::Cpu, &scene, &BuildOptions::default(), &path, &NoProgress)?;
/// let file = mlbvh::format::MlbvhFile::open(&path)?;
/// let ray = Ray::new(glam::Vec3::new(0.5, 0.5, -5.0), glam::Vec3::Z, 0.0, f32::INFINITY);
/// let (hits, stats) = trace(&file, &[ray], &TraceOptions::default())?;
/// assert_eq!(stats.rays, 1);
/// println!("t = {}, triangle {}", hits[0].t, hits[0].tri);
/// # std::fs::remove_file(path).ok();
/// # Ok::<(), mlbvh::Error>(())
/// ```
pub fn trace(file: &MlbvhFile, rays: &[Ray], options: &TraceOptions) -> Result<(Vec<Hit>, TraceStats)> {
    let largest = file.blocks().iter().map(|e| e.length).max().unwrap_or(0);
    if options.ram_budget < largest {
        return Err(Error::InvalidOption {
            name: "RAM budget",
            what: format!("{} bytes is smaller than the largest block ({largest} bytes)", options.ram_budget),
        });
    }
    let mut cache = BlockCache::new(file, options.ram_budget);
    let mut hits = vec![Hit::MISS; rays.len()];
    let mut stats = TraceStats { rays: rays.len() as u64, ..Default::default() };
    let batch = options.batch.max(1);
    for (k, chunk) in rays.chunks(batch).enumerate() {
        let base = k * batch;
        let out = &mut hits[base..base + chunk.len()];
        trace_batch(file, chunk, options.query, &mut cache, out, &mut stats)?;
    }
    stats.hits = hits.iter().filter(|h| h.is_hit()).count() as u64;
    stats.block_reads = cache.reads;
    stats.bytes_read = cache.bytes_read;
    Ok((hits, stats))
}

fn trace_batch(
    file: &MlbvhFile,
    rays: &[Ray],
    query: Query,
    cache: &mut BlockCache<'_>,
    hits: &mut [Hit],
    stats: &mut TraceStats,
) -> Result<()> {
    // 1. Top-level pass.
    let t = Instant::now();
    let top = file.top();
    let mut records = Vec::new();
    let mut stack = Vec::with_capacity(64);
    for (i, r) in rays.iter().enumerate() {
        if !r.is_valid() {
            stats.invalid_rays += 1;
            continue;
        }
        if top.is_empty() {
            continue;
        }
        let (o, inv) = (r.origin(), r.dir().recip());
        stack.clear();
        stack.push(0usize);
        while let Some(n) = stack.pop() {
            let node = &top[n];
            let Some(te) = ray_box(o, inv, r.tmin, r.tmax, Vec3::from_array(node.min), Vec3::from_array(node.max)) else { continue };
            if node.is_leaf() {
                records.push(Record { ray: i as u32, block: node.first, t_entry: te, _pad: 0 });
            } else {
                stack.extend([node.first as usize, node.first as usize + 1]);
            }
        }
    }
    stats.records += records.len() as u64;
    stats.seconds_top += t.elapsed().as_secs_f64();

    // 2. Clustering: beams of one block, rays in order.
    let t = Instant::now();
    records.sort_unstable_by_key(|r| (r.block, r.ray));
    stats.seconds_cluster += t.elapsed().as_secs_f64();

    // 3. Block pass, block by block.
    let t = Instant::now();
    for beam in records.chunk_by(|a, b| a.block == b.block) {
        let block = cache.get(beam[0].block)?;
        for rec in beam {
            let h = &mut hits[rec.ray as usize];
            let done = match query {
                Query::Closest => rec.t_entry > h.t,
                Query::Any => h.is_hit(),
            };
            if done {
                stats.records_skipped += 1;
                continue;
            }
            intersect_block(&block, &rays[rec.ray as usize], query, h, &mut stack);
        }
    }
    stats.seconds_blocks += t.elapsed().as_secs_f64();
    Ok(())
}

/// Traverses one block's tree, improving `hit`. Equal distances keep the
/// smaller triangle id, so the result does not depend on block order.
fn intersect_block(b: &BlockData, r: &Ray, query: Query, hit: &mut Hit, stack: &mut Vec<usize>) {
    if b.nodes.is_empty() {
        return;
    }
    let (o, inv) = (r.origin(), r.dir().recip());
    stack.clear();
    stack.push(0);
    while let Some(n) = stack.pop() {
        let node = &b.nodes[n];
        let tmax = hit.t.min(r.tmax);
        if ray_box(o, inv, r.tmin, tmax, Vec3::from_array(node.min), Vec3::from_array(node.max)).is_none() {
            continue;
        }
        if !node.is_leaf() {
            stack.extend([node.first as usize, node.first as usize + 1]);
            continue;
        }
        for t in &b.tris[node.first as usize..(node.first + node.count) as usize] {
            if let Some((d, u, v)) = ray_triangle(r, t.vertices())
                && (d < hit.t || (d == hit.t && t.id < hit.tri)) {
                    *hit = Hit { t: d, tri: t.id, u, v };
                    if query == Query::Any {
                        return;
                    }
                }
        }
    }
}
