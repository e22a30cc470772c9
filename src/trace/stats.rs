//! What a trace did: [`TraceStats`], summed over batches.

/// What a trace did.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize))]
pub struct TraceStats {
    pub rays: u64,
    pub hits: u64,
    /// Rays refused as invalid (reported as misses).
    pub invalid_rays: u64,
    pub records: u64,
    /// Records skipped: the ray's hit was already nearer than the block.
    pub records_skipped: u64,
    /// Blocks read from disk (a block evicted and needed again counts again).
    pub block_reads: u64,
    pub bytes_read: u64,
    /// Block uploads to the GPU.
    pub block_uploads: u64,
    /// Blocks freed from GPU memory to make room (paging on the GPU).
    pub gpu_evictions: u64,
    pub bytes_uploaded: u64,
    /// Ray batches traced (each runs all three phases): a sweep whose
    /// records are bucketed in RAM is one; a sweep whose blocks stay on the
    /// GPU runs as many as fit its budget.
    pub batches: u64,
    /// Sweeps: sets of rays held at once, each a walk over their blocks.
    pub sweeps: u64,
    /// GPU batches redone smaller because they did not fit.
    pub batch_retries: u64,
    /// Beams traced (a block with records in a batch is one beam).
    pub beams: u64,
    /// Beams whose block was already on the GPU (no upload).
    pub resident_beams: u64,
    /// Most bytes of the RAM budget held at once: cached blocks, the
    /// read-ahead, and the sweep's rays, hits and records (over the
    /// tracer's life).
    pub peak_ram_bytes: u64,
    /// Most GPU bytes held at once (0 on the CPU).
    pub peak_gpu_bytes: u64,
    pub seconds_top: f64,
    pub seconds_cluster: f64,
    /// Block pass, without the time spent waiting for block reads.
    pub seconds_blocks: f64,
    /// Time the block pass waited for a block to come off the disk.
    pub seconds_io_wait: f64,
    /// Time spent reading blocks, most of it on the read-ahead thread while
    /// the block pass ran (`seconds_read - seconds_io_wait` was hidden).
    pub seconds_read: f64,
}

impl TraceStats {
    /// The share of `seconds` (a trace's wall time) spent waiting for
    /// blocks to come off the disk.
    pub fn io_wait_share(&self, seconds: f64) -> f64 {
        if seconds > 0.0 { self.seconds_io_wait / seconds } else { 0.0 }
    }

    /// Adds a block pass that took `secs` in all, `io` of it spent on
    /// block reads.
    pub(crate) fn add_block_pass(&mut self, secs: f64, io: IoTimes) {
        self.seconds_blocks += secs - io.wait;
        self.seconds_io_wait += io.wait;
        self.seconds_read += io.read;
    }

    /// Adds the counts and times of `o` (peaks take the larger).
    pub fn add(&mut self, o: &TraceStats) {
        self.rays += o.rays;
        self.hits += o.hits;
        self.invalid_rays += o.invalid_rays;
        self.records += o.records;
        self.records_skipped += o.records_skipped;
        self.block_reads += o.block_reads;
        self.bytes_read += o.bytes_read;
        self.block_uploads += o.block_uploads;
        self.gpu_evictions += o.gpu_evictions;
        self.bytes_uploaded += o.bytes_uploaded;
        self.batches += o.batches;
        self.sweeps += o.sweeps;
        self.batch_retries += o.batch_retries;
        self.beams += o.beams;
        self.resident_beams += o.resident_beams;
        self.peak_ram_bytes = self.peak_ram_bytes.max(o.peak_ram_bytes);
        self.peak_gpu_bytes = self.peak_gpu_bytes.max(o.peak_gpu_bytes);
        self.seconds_top += o.seconds_top;
        self.seconds_cluster += o.seconds_cluster;
        self.seconds_blocks += o.seconds_blocks;
        self.seconds_io_wait += o.seconds_io_wait;
        self.seconds_read += o.seconds_read;
    }
}

/// Seconds a block pass spent on block reads ([`super::paging::walk`]).
#[derive(Clone, Copy, Debug, Default)]
pub(crate) struct IoTimes {
    /// Waiting for a block to come off the disk.
    pub wait: f64,
    /// Reading blocks, on either thread (`read - wait` was hidden).
    pub read: f64,
}
