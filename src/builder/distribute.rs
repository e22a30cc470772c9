//! Between blocking and the per-block trees (paper Algorithm 2): each
//! block's triangles, gathered from one pass over the source. Host work on
//! either backend: the source streams from host memory or disk.

use super::Blocked;
use crate::error::Result;
use crate::scene::{Triangle, TriangleSource};

/// Each block's triangles and their ids, in id order.
#[derive(Clone, Debug, Default)]
pub struct Distributed {
    /// Block `b`'s triangles; `ids[b][k]` is the id of `tris[b][k]`.
    pub tris: Vec<Vec<Triangle>>,
    pub ids: Vec<Vec<u32>>,
    /// The largest triangle id in any block (0 when there is none).
    pub max_id: u32,
}

/// Gathers every block's triangles of `blocked` from one pass over `source`.
pub fn run(blocked: &Blocked, source: &dyn TriangleSource) -> Result<Distributed> {
    let max_id = blocked.ids.iter().copied().max().unwrap_or(0);
    let mut block_of = vec![u32::MAX; max_id as usize + 1];
    for b in 0..blocked.blocks().len() {
        for &id in blocked.block_ids(b) {
            block_of[id as usize] = b as u32;
        }
    }
    let mut tris: Vec<Vec<Triangle>> =
        blocked.blocks().iter().map(|b| Vec::with_capacity(b.len as usize)).collect();
    let mut ids: Vec<Vec<u32>> =
        blocked.blocks().iter().map(|b| Vec::with_capacity(b.len as usize)).collect();
    source.for_each_chunk(&mut |c| {
        for (t, &id) in c.triangles.iter().zip(c.ids) {
            let b = block_of[id as usize] as usize;
            tris[b].push(*t);
            ids[b].push(id);
        }
        Ok(())
    })?;
    Ok(Distributed { tris, ids, max_id })
}
