//! GPU memory budget: every buffer mlbvh allocates is charged here, the
//! charge returns on drop, and the peak is recorded.

use crate::error::{Error, Result};
use std::sync::Arc;
use std::sync::Mutex;

/// Smallest GPU budget mlbvh accepts.
pub const MIN_BUDGET_BYTES: u64 = 4 << 20;

/// The GPU budget of [`super::GpuOptions::default`], and the one the tests
/// and tools use when nothing else is asked for.
pub const DEFAULT_BUDGET_BYTES: u64 = 256 << 20;

/// Rejects a budget below [`MIN_BUDGET_BYTES`]: the one check, for a GPU
/// context and for the CPU device alike.
pub(crate) fn check_limit(bytes: u64) -> Result<()> {
    if bytes < MIN_BUDGET_BYTES {
        return Err(Error::InvalidOption {
            name: "gpu budget",
            what: format!("{bytes} bytes is below the minimum of {MIN_BUDGET_BYTES} bytes"),
        });
    }
    Ok(())
}

#[derive(Debug, Default)]
struct State {
    in_use: u64,
    peak: u64,
}

/// A byte budget shared by all buffers of one [`super::GpuContext`].
#[derive(Clone, Debug)]
pub struct Budget {
    limit: u64,
    state: Arc<Mutex<State>>,
}

impl Budget {
    pub fn new(limit: u64) -> Self {
        Budget { limit, state: Arc::default() }
    }
    /// The budget in bytes.
    pub fn limit(&self) -> u64 {
        self.limit
    }
    /// Bytes currently allocated.
    pub fn in_use(&self) -> u64 {
        self.lock().in_use
    }
    /// Highest `in_use` seen since creation or the last [`Budget::reset_peak`].
    pub fn peak(&self) -> u64 {
        self.lock().peak
    }
    pub fn reset_peak(&self) {
        let mut s = self.lock();
        s.peak = s.in_use;
    }
    /// Bytes still free.
    pub fn available(&self) -> u64 {
        self.limit.saturating_sub(self.in_use())
    }
    fn lock(&self) -> std::sync::MutexGuard<'_, State> {
        // A poisoned lock only means another thread panicked mid-update of
        // two integers; the numbers are still usable.
        self.state.lock().unwrap_or_else(|e| e.into_inner())
    }
    pub(crate) fn charge(&self, stage: &'static str, bytes: u64) -> Result<Charge> {
        let mut s = self.lock();
        if s.in_use + bytes > self.limit {
            return Err(Error::Budget { stage, requested: bytes, in_use: s.in_use, budget: self.limit });
        }
        s.in_use += bytes;
        s.peak = s.peak.max(s.in_use);
        Ok(Charge { budget: self.clone(), bytes })
    }
}

/// A charge against the budget, returned on drop.
#[derive(Debug)]
pub(crate) struct Charge {
    budget: Budget,
    bytes: u64,
}

impl Drop for Charge {
    fn drop(&mut self) {
        self.budget.lock().in_use -= self.bytes;
    }
}

/// A wgpu buffer charged to the budget, or a range of a caller's buffer
/// (not charged: the caller owns that memory).
#[derive(Debug)]
pub struct GpuBuffer {
    pub(crate) buffer: wgpu::Buffer,
    offset: u64,
    size: u64,
    charge: Option<Charge>,
}

impl GpuBuffer {
    pub(crate) fn new(buffer: wgpu::Buffer, charge: Charge) -> Self {
        GpuBuffer { size: buffer.size(), buffer, offset: 0, charge: Some(charge) }
    }
    /// `size` bytes of the caller's `buffer` from `offset`.
    pub(crate) fn view(buffer: &wgpu::Buffer, offset: u64, size: u64) -> Self {
        GpuBuffer { buffer: buffer.clone(), offset, size, charge: None }
    }
    pub fn size(&self) -> u64 {
        self.size
    }
    /// Where this buffer's bytes start in [`Self::raw`].
    pub fn offset(&self) -> u64 {
        self.offset
    }
    pub fn raw(&self) -> &wgpu::Buffer {
        &self.buffer
    }
    pub(crate) fn binding(&self) -> wgpu::BindingResource<'_> {
        wgpu::BindingResource::Buffer(wgpu::BufferBinding {
            buffer: &self.buffer,
            offset: self.offset,
            size: std::num::NonZeroU64::new(self.size),
        })
    }
}

impl Drop for GpuBuffer {
    fn drop(&mut self) {
        // Free the memory now rather than when wgpu gets round to it, so the
        // budget's accounting matches what the device holds. A caller's
        // buffer is left alone.
        if self.charge.is_some() {
            self.buffer.destroy();
        }
    }
}
