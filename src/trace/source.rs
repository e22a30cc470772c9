//! Where a streamed trace's rays come from ([`RaySource`]): a ray file
//! ([`super::RayReader`]), an iterator ([`RayIter`]) or a slice.

use super::ray::Ray;
use crate::error::Result;

/// Rays for [`super::Tracer::trace_stream`], pulled as the tracer's RAM
/// budget has room for them, so a ray set larger than RAM can be traced.
pub trait RaySource {
    /// Appends at most `max` rays to `out` and returns how many; 0 once
    /// there are no more. An error stops the trace and is returned by it.
    fn next_rays(&mut self, max: usize, out: &mut Vec<Ray>) -> Result<usize>;

    /// At most how many rays are left, where known: the tracer then holds
    /// no more room for rays than they need.
    fn remaining(&self) -> Option<u64> {
        None
    }
}

impl RaySource for super::RayReader {
    fn next_rays(&mut self, max: usize, out: &mut Vec<Ray>) -> Result<usize> {
        self.read(max, out)
    }
    fn remaining(&self) -> Option<u64> {
        self.rays_left()
    }
}

/// Rays from an iterator, as a [`RaySource`]: its size hint's upper bound
/// (where it has one) is taken as the rays left.
pub struct RayIter<I>(pub I);

impl<I: Iterator<Item = Ray>> RaySource for RayIter<I> {
    fn next_rays(&mut self, max: usize, out: &mut Vec<Ray>) -> Result<usize> {
        let before = out.len();
        out.extend(self.0.by_ref().take(max));
        Ok(out.len() - before)
    }
    fn remaining(&self) -> Option<u64> {
        self.0.size_hint().1.map(|n| n as u64)
    }
}

/// A slice's rays, in order.
pub(super) struct SliceRays<'r> {
    pub rays: &'r [Ray],
    pub at: usize,
}

impl RaySource for SliceRays<'_> {
    fn next_rays(&mut self, max: usize, out: &mut Vec<Ray>) -> Result<usize> {
        let n = max.min(self.rays.len() - self.at);
        out.extend_from_slice(&self.rays[self.at..self.at + n]);
        self.at += n;
        Ok(n)
    }
    fn remaining(&self) -> Option<u64> {
        Some((self.rays.len() - self.at) as u64)
    }
}

/// A source with rays pulled from it and handed back in front of it (a
/// sweep that ran out of room part-way, or the rays a tracer counted
/// records of to size its first sweep).
pub(super) struct Carry<'s> {
    /// Rays to hand out before the source's.
    pub front: Vec<Ray>,
    pub source: &'s mut dyn RaySource,
}

impl Carry<'_> {
    /// Puts `rays` back in front, before any rays already there.
    pub fn unread(&mut self, rays: impl IntoIterator<Item = Ray>) {
        let back: Vec<Ray> = rays.into_iter().collect();
        self.front.splice(0..0, back);
    }

    /// Reads up to `n` rays into the front (without handing them out) and
    /// returns them: a sample at the start of the stream.
    pub fn peek(&mut self, n: usize) -> Result<&[Ray]> {
        while self.front.len() < n {
            let want = n - self.front.len();
            if self.source.next_rays(want, &mut self.front)? == 0 {
                break;
            }
        }
        Ok(&self.front[..n.min(self.front.len())])
    }
}

impl RaySource for Carry<'_> {
    fn next_rays(&mut self, max: usize, out: &mut Vec<Ray>) -> Result<usize> {
        if !self.front.is_empty() {
            let n = max.min(self.front.len());
            out.extend(self.front.drain(..n));
            return Ok(n);
        }
        self.source.next_rays(max, out)
    }
    fn remaining(&self) -> Option<u64> {
        self.source.remaining().map(|n| n + self.front.len() as u64)
    }
}
