//! Progress of long work (build stages, trace batches), for a progress bar.

/// Receives progress of long work (the builder's stages, trace batches), for a progress bar.
pub trait Progress {
    /// `done` of `total` units (triangles or keys) of `stage` are finished.
    fn update(&self, stage: &'static str, done: u64, total: u64);
}

/// Ignores progress.
pub struct NoProgress;
impl Progress for NoProgress {
    fn update(&self, _: &'static str, _: u64, _: u64) {}
}
