//! The GPU context: adapter and device (ours or the caller's), limits,
//! budget, kernel cache, upload/readback, dispatch and error capture.

use super::budget::{Budget, GpuBuffer};
use super::kernel::Kernel;
use super::shaders::{Entry, Shader};
use crate::error::{Error, Result};
use std::collections::HashMap;
use std::sync::{Arc, Mutex};

/// Options for a [`GpuContext`].
#[derive(Clone, Debug)]
pub struct GpuOptions {
    /// Bytes of GPU memory mlbvh may hold at one time, all buffers together.
    /// The one budget of a run: the builder sizes blocks for it and every
    /// buffer is charged to it (`Device::budget`).
    pub budget_bytes: u64,
    /// Caps the bytes of one storage binding below the adapter's own limit.
    /// Tests use this to force chunking on small inputs; `None` uses the
    /// adapter's `max_storage_buffer_binding_size`.
    pub max_binding_bytes: Option<u64>,
    /// Request the SUBGROUP feature when the adapter has it. No pass
    /// requires it; tests turn it off to check that everything works on a
    /// device without it.
    pub subgroups: bool,
}

impl Default for GpuOptions {
    fn default() -> Self {
        GpuOptions {
            budget_bytes: super::budget::DEFAULT_BUDGET_BYTES,
            max_binding_bytes: None,
            subgroups: true,
        }
    }
}

/// Bytes of the readback staging buffer under a budget: a sixteenth of it,
/// 64 KiB to 4 MiB.
pub fn staging_bytes_for(budget: u64) -> u64 {
    (budget / 16).clamp(64 << 10, 4 << 20) & !255
}

/// A wgpu device with mlbvh's budget, limits and kernels.
pub struct GpuContext {
    pub(crate) device: wgpu::Device,
    pub(crate) queue: wgpu::Queue,
    adapter_name: String,
    budget: Budget,
    max_binding: u64,
    max_buffer: u64,
    max_workgroups: u32,
    offset_align: u64,
    subgroup_size: Option<u32>,
    kernels: Mutex<HashMap<&'static str, Arc<Kernel>>>,
    errors: Arc<Mutex<Vec<String>>>,
    readbacks: std::sync::atomic::AtomicU64,
}

impl std::fmt::Debug for GpuContext {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GpuContext")
            .field("adapter", &self.adapter_name)
            .field("budget", &self.budget.limit())
            .field("max_binding", &self.max_binding)
            .finish()
    }
}

impl GpuContext {
    /// Creates a headless device. `WGPU_ADAPTER_NAME` (e.g. `llvmpipe`)
    /// picks the adapter, as in the wgpu examples; `WGPU_BACKEND` the API.
    ///
    /// ```no_run
    /// let gpu = mlbvh::GpuContext::new(mlbvh::GpuOptions { budget_bytes: 64 << 20, ..Default::default() })?;
    /// println!("{}", gpu.adapter_name());
    /// # Ok::<(), mlbvh::Error>(())
    /// ```
    pub fn new(options: GpuOptions) -> Result<GpuContext> {
        let mut desc = wgpu::InstanceDescriptor::new_without_display_handle_from_env();
        // Compute needs a primary API; probing GL only adds noise (EGL).
        desc.backends = wgpu::Backends::from_env().unwrap_or(wgpu::Backends::PRIMARY);
        let instance = wgpu::Instance::new(desc);
        let adapter = pollster::block_on(wgpu::util::initialize_adapter_from_env_or_default(&instance, None))
            .map_err(|e| Error::NoAdapter(e.to_string()))?;
        let info = adapter.get_info();
        let mut features = wgpu::Features::empty();
        if options.subgroups && adapter.features().contains(wgpu::Features::SUBGROUP) {
            features |= wgpu::Features::SUBGROUP;
        }
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("mlbvh"),
            required_features: features,
            required_limits: adapter.limits(),
            experimental_features: wgpu::ExperimentalFeatures::disabled(),
            memory_hints: wgpu::MemoryHints::MemoryUsage,
            trace: wgpu::Trace::Off,
        }))
        .map_err(|e| Error::Device(e.to_string()))?;
        let name = format!("{} ({:?})", info.name, info.backend);
        let subgroup =
            features.contains(wgpu::Features::SUBGROUP).then(|| adapter.get_info().subgroup_min_size.max(1));
        let errors: Arc<Mutex<Vec<String>>> = Arc::default();
        let sink = errors.clone();
        // A backstop: every call mlbvh makes is in an error scope, but wgpu's
        // default for an error outside one is to panic.
        device.on_uncaptured_error(Arc::new(move |e: wgpu::Error| {
            sink.lock().unwrap_or_else(|p| p.into_inner()).push(e.to_string());
        }));
        Self::build(device, queue, name, subgroup, options, errors)
    }

    /// Wraps a caller's device and queue (a renderer's own). mlbvh only
    /// uses features the device already has.
    pub fn from_device(device: wgpu::Device, queue: wgpu::Queue, options: GpuOptions) -> Result<GpuContext> {
        let subgroup = device
            .features()
            .contains(wgpu::Features::SUBGROUP)
            .then(|| device.adapter_info().subgroup_min_size.max(1));
        // The caller's uncaptured-error handler stays theirs: mlbvh's own
        // errors are caught by error scopes around each call.
        Self::build(device, queue, "caller's device".into(), subgroup, options, Arc::default())
    }

    fn build(
        device: wgpu::Device,
        queue: wgpu::Queue,
        adapter_name: String,
        subgroup_size: Option<u32>,
        options: GpuOptions,
        errors: Arc<Mutex<Vec<String>>>,
    ) -> Result<GpuContext> {
        super::budget::check_limit(options.budget_bytes)?;
        let limits = device.limits();
        let mut max_binding = limits.max_storage_buffer_binding_size;
        if let Some(cap) = options.max_binding_bytes {
            max_binding = max_binding.min(cap.max(256));
        }
        Ok(GpuContext {
            device,
            queue,
            adapter_name,
            budget: Budget::new(options.budget_bytes),
            max_binding: max_binding & !3,
            max_buffer: limits.max_buffer_size,
            max_workgroups: limits.max_compute_workgroups_per_dimension,
            offset_align: limits.min_storage_buffer_offset_alignment.max(4) as u64,
            subgroup_size,
            kernels: Mutex::default(),
            errors,
            readbacks: Default::default(),
        })
    }

    pub fn adapter_name(&self) -> &str {
        &self.adapter_name
    }
    /// True for a software adapter (device type `Cpu`: lavapipe, llvmpipe,
    /// WARP), which runs the GPU passes on the host's own cores.
    pub fn is_software(&self) -> bool {
        self.device.adapter_info().device_type == wgpu::DeviceType::Cpu
    }
    pub fn budget(&self) -> &Budget {
        &self.budget
    }
    /// Largest storage binding mlbvh will use, in bytes.
    pub fn max_binding_bytes(&self) -> u64 {
        self.max_binding.min(self.max_buffer)
    }
    /// Alignment of a storage binding's offset, in bytes.
    pub fn offset_alignment(&self) -> u64 {
        self.offset_align
    }
    /// The subgroup size when the device has the SUBGROUP feature.
    pub fn subgroup_size(&self) -> Option<u32> {
        self.subgroup_size
    }
    pub fn device(&self) -> &wgpu::Device {
        &self.device
    }
    pub fn queue(&self) -> &wgpu::Queue {
        &self.queue
    }

    /// Runs `f` inside validation and out-of-memory error scopes; an error
    /// wgpu reports there comes back as [`Error::Gpu`] for `stage`.
    pub(crate) fn scoped<T>(&self, stage: &'static str, f: impl FnOnce() -> T) -> Result<T> {
        let validation = self.device.push_error_scope(wgpu::ErrorFilter::Validation);
        let memory = self.device.push_error_scope(wgpu::ErrorFilter::OutOfMemory);
        let out = f();
        let oom = pollster::block_on(memory.pop());
        let invalid = pollster::block_on(validation.pop());
        if let Some(e) = oom.or(invalid) {
            return Err(Error::Gpu { stage, what: e.to_string() });
        }
        self.check(stage)?;
        Ok(out)
    }

    /// The kernel of `shader` (a handle such as `shaders::SBVH`), compiled
    /// on first use.
    pub(crate) fn kernel(&self, shader: Shader) -> Result<Arc<Kernel>> {
        let mut k = self.kernels.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(k) = k.get(shader.name) {
            return Ok(k.clone());
        }
        let kernel = Arc::new(self.scoped(shader.name, || Kernel::new(&self.device, shader))?);
        k.insert(shader.name, kernel.clone());
        Ok(kernel)
    }

    /// Bytes of `n` values of `T`, for a buffer or a readback; past `u64`
    /// it is refused, as no adapter holds such a buffer.
    pub(crate) fn bytes_for<T>(&self, stage: &'static str, n: u64) -> Result<u64> {
        super::checked_bytes_of::<T>(n).ok_or_else(|| Error::Gpu {
            stage,
            what: format!(
                "a buffer of {n} × {} bytes exceeds the adapter's max_buffer_size {}",
                size_of::<T>(),
                self.max_buffer
            ),
        })
    }

    /// A storage buffer of `n` values of `T`, charged to the budget.
    pub(crate) fn buffer_for<T>(&self, stage: &'static str, n: u64) -> Result<GpuBuffer> {
        self.buffer(stage, self.bytes_for::<T>(stage, n)?)
    }

    /// Bytes [`GpuContext::buffer`] allocates (and charges) for `size`:
    /// at least 4, rounded up to 4; `None` past `u64`.
    pub(crate) fn allocated_bytes(size: u64) -> Option<u64> {
        size.max(4).checked_next_multiple_of(4)
    }

    /// A storage buffer of `size` bytes (rounded up to 4), charged to the budget.
    pub(crate) fn buffer(&self, stage: &'static str, size: u64) -> Result<GpuBuffer> {
        let size = match Self::allocated_bytes(size) {
            Some(s) if s <= self.max_buffer => s,
            rounded => {
                return Err(Error::Gpu {
                    stage,
                    what: format!(
                        "buffer of {} bytes exceeds the adapter's max_buffer_size {}",
                        rounded.unwrap_or(size),
                        self.max_buffer
                    ),
                });
            }
        };
        let charge = self.budget.charge(stage, size)?;
        let buffer = self.scoped(stage, || {
            self.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some(stage),
                size,
                usage: wgpu::BufferUsages::STORAGE
                    | wgpu::BufferUsages::COPY_SRC
                    | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            })
        })?;
        Ok(GpuBuffer::new(buffer, charge))
    }

    /// A buffer holding `data` that the workgroup counts of indirect
    /// dispatches ([`Self::dispatch_indirect`]) and parameters to copy into
    /// uniforms ([`Self::copy`]) are read from; the GPU refills it by copy.
    /// Charged to the budget.
    pub(crate) fn control_buffer(&self, stage: &'static str, data: &[u8]) -> Result<GpuBuffer> {
        self.upload_with(
            stage,
            data,
            wgpu::BufferUsages::STORAGE
                | wgpu::BufferUsages::INDIRECT
                | wgpu::BufferUsages::COPY_SRC
                | wgpu::BufferUsages::COPY_DST,
        )
    }

    /// A storage buffer holding `data`, charged to the budget.
    pub(crate) fn upload(&self, stage: &'static str, data: &[u8]) -> Result<GpuBuffer> {
        self.upload_with(
            stage,
            data,
            wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC | wgpu::BufferUsages::COPY_DST,
        )
    }

    /// A uniform buffer holding `params`.
    pub(crate) fn uniform<T: bytemuck::Pod>(&self, stage: &'static str, params: &T) -> Result<GpuBuffer> {
        // COPY_DST: a pass's parameters may be copied in from a buffer the
        // GPU wrote ([`Self::copy`]).
        self.upload_with(
            stage,
            bytemuck::bytes_of(params),
            wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
        )
    }

    fn upload_with(&self, stage: &'static str, data: &[u8], usage: wgpu::BufferUsages) -> Result<GpuBuffer> {
        let size = (data.len() as u64).max(16).next_multiple_of(16);
        let charge = self.budget.charge(stage, size)?;
        let buffer = self.scoped(stage, || {
            self.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some(stage),
                size,
                usage,
                mapped_at_creation: true,
            })
        })?;
        {
            let mut view = buffer
                .slice(..)
                .get_mapped_range_mut()
                .map_err(|e| Error::Gpu { stage, what: format!("upload mapping: {e}") })?;
            view.slice(..data.len()).copy_from_slice(data);
        }
        buffer.unmap();
        Ok(GpuBuffer::new(buffer, charge))
    }

    /// Writes `data` into `dst` at `offset` (both multiples of 4).
    pub(crate) fn write(&self, stage: &'static str, dst: &GpuBuffer, offset: u64, data: &[u8]) -> Result<()> {
        self.scoped(stage, || self.queue.write_buffer(&dst.buffer, offset, data))
    }

    /// Records one dispatch of `entry` (a handle of `kernel`'s shader such
    /// as `shaders::sbvh::DECIDE`) with `buffers` bound in slot order. `groups` workgroups are laid out 2-D when they exceed one
    /// dimension; shaders flatten them with `flat_group()` (common.wgsl).
    pub(crate) fn dispatch(
        &self,
        encoder: &mut wgpu::CommandEncoder,
        kernel: &Kernel,
        entry: Entry,
        buffers: &[&GpuBuffer],
        groups: u32,
    ) -> Result<()> {
        kernel.pipeline(entry)?;
        if groups == 0 {
            return Ok(());
        }
        let bg = self.bind(kernel, buffers)?;
        self.dispatch_bound(encoder, kernel, entry, &bg, groups)
    }

    /// A bind group of `buffers` (in slot order) for `kernel`'s entries, for
    /// many dispatches over the same buffers.
    pub(crate) fn bind(&self, kernel: &Kernel, buffers: &[&GpuBuffer]) -> Result<wgpu::BindGroup> {
        debug_assert_eq!(buffers.len(), kernel.shader.bindings.len(), "{}", kernel.shader.name);
        let entries: Vec<wgpu::BindGroupEntry> = buffers
            .iter()
            .enumerate()
            .map(|(i, b)| wgpu::BindGroupEntry { binding: i as u32, resource: b.binding() })
            .collect();
        self.scoped(kernel.shader.name, || {
            self.device.create_bind_group(&wgpu::BindGroupDescriptor {
                label: Some(kernel.shader.name),
                layout: &kernel.layout,
                entries: &entries,
            })
        })
    }

    /// [`Self::dispatch`] with a bind group from [`Self::bind`].
    pub(crate) fn dispatch_bound(
        &self,
        encoder: &mut wgpu::CommandEncoder,
        kernel: &Kernel,
        entry: Entry,
        bind: &wgpu::BindGroup,
        groups: u32,
    ) -> Result<()> {
        let pipeline = kernel.pipeline(entry)?;
        if groups == 0 {
            return Ok(());
        }
        let x = groups.min(self.max_workgroups);
        let y = groups.div_ceil(x);
        Self::pass(encoder, pipeline, entry, bind).dispatch_workgroups(x, y, 1);
        Ok(())
    }

    /// A compute pass of `entry` with its pipeline and bind group set.
    fn pass<'e>(
        encoder: &'e mut wgpu::CommandEncoder,
        pipeline: &wgpu::ComputePipeline,
        entry: Entry,
        bind: &wgpu::BindGroup,
    ) -> wgpu::ComputePass<'e> {
        let mut pass = encoder.begin_compute_pass(&wgpu::ComputePassDescriptor {
            label: Some(entry.name),
            timestamp_writes: None,
        });
        pass.set_pipeline(pipeline);
        pass.set_bind_group(0, bind, &[]);
        pass
    }

    /// Records a dispatch of `entry` whose workgroup counts the GPU wrote:
    /// three u32 (x, y, z) at byte `offset` of `args` (a
    /// [`Self::control_buffer`]), laid out as [`Self::dispatch`] lays out
    /// a count (see [`Self::max_workgroups`]); zero counts run nothing.
    pub(crate) fn dispatch_indirect(
        &self,
        encoder: &mut wgpu::CommandEncoder,
        kernel: &Kernel,
        entry: Entry,
        bind: &wgpu::BindGroup,
        args: &GpuBuffer,
        offset: u64,
    ) -> Result<()> {
        let pipeline = kernel.pipeline(entry)?;
        Self::pass(encoder, pipeline, entry, bind)
            .dispatch_workgroups_indirect(&args.buffer, args.offset() + offset);
        Ok(())
    }

    /// Records a copy of `size` bytes (a multiple of 4) from `src` at
    /// `src_offset` to `dst` at `dst_offset`.
    pub(crate) fn copy(
        &self,
        encoder: &mut wgpu::CommandEncoder,
        src: &GpuBuffer,
        src_offset: u64,
        dst: &GpuBuffer,
        dst_offset: u64,
        size: u64,
    ) {
        encoder.copy_buffer_to_buffer(
            &src.buffer,
            src.offset() + src_offset,
            &dst.buffer,
            dst.offset() + dst_offset,
            size,
        );
    }

    /// Most workgroups a dispatch has in one dimension: a count above it is
    /// laid out 2-D, `x` this many (see [`Self::dispatch`]).
    pub(crate) fn max_workgroups(&self) -> u32 {
        self.max_workgroups
    }

    /// Host read-backs so far ([`Self::read`] calls), for tests that count
    /// a pass's round trips.
    pub fn readbacks(&self) -> u64 {
        self.readbacks.load(std::sync::atomic::Ordering::Relaxed)
    }

    pub(crate) fn encoder(&self) -> wgpu::CommandEncoder {
        self.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: None })
    }

    /// Submits `encoder` and waits for the GPU to finish it (not for work
    /// other threads submitted after it: two blocks building at once each
    /// wait for their own).
    pub(crate) fn run(&self, stage: &'static str, encoder: wgpu::CommandEncoder) -> Result<()> {
        let index = self.submit(stage, encoder)?;
        self.wait_for(stage, Some(index))
    }

    /// Submits `encoder` without waiting; [`Self::wait`] waits for it.
    pub(crate) fn submit(
        &self,
        stage: &'static str,
        encoder: wgpu::CommandEncoder,
    ) -> Result<wgpu::SubmissionIndex> {
        self.scoped(stage, || self.queue.submit([encoder.finish()]))
    }

    /// Waits until the GPU has finished everything submitted.
    pub(crate) fn wait(&self, stage: &'static str) -> Result<()> {
        self.wait_for(stage, None)
    }

    /// Waits until the GPU has finished submission `index` (everything
    /// submitted, for `None`), running the callbacks of what finished.
    fn wait_for(&self, stage: &'static str, index: Option<wgpu::SubmissionIndex>) -> Result<()> {
        self.device
            .poll(wgpu::PollType::Wait { submission_index: index, timeout: None })
            .map_err(|e| Error::Gpu { stage, what: e.to_string() })?;
        self.check(stage)
    }

    /// Turns any error wgpu reported since the last check into ours.
    fn check(&self, stage: &'static str) -> Result<()> {
        let mut e = self.errors.lock().unwrap_or_else(|p| p.into_inner());
        if e.is_empty() {
            return Ok(());
        }
        let what = e.join("; ");
        e.clear();
        Err(Error::Gpu { stage, what })
    }

    /// Bytes of the staging buffer used for readback: small, so readback
    /// never dominates the budget.
    pub(crate) fn staging_bytes(&self) -> u64 {
        staging_bytes_for(self.budget.limit())
    }

    /// Reads `len` bytes of `src` from `offset` back to the host, through a
    /// staging buffer of [`Self::staging_bytes`].
    pub(crate) fn read(
        &self,
        stage: &'static str,
        src: &GpuBuffer,
        offset: u64,
        len: u64,
    ) -> Result<Vec<u8>> {
        let mut out = Vec::with_capacity(len as usize);
        if len == 0 {
            return Ok(out);
        }
        self.readbacks.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let piece = self.staging_bytes().min(len.next_multiple_of(4));
        let charge = self.budget.charge(stage, piece)?;
        let staging = self.scoped(stage, || {
            self.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("staging"),
                size: piece,
                usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            })
        })?;
        let staging = GpuBuffer::new(staging, charge);
        let mut done = 0u64;
        while done < len {
            let n = piece.min(len - done);
            let n4 = n.next_multiple_of(4);
            let mut enc = self.encoder();
            enc.copy_buffer_to_buffer(&src.buffer, src.offset() + offset + done, &staging.buffer, 0, n4);
            let index = self.submit(stage, enc)?;
            self.wait_for(stage, Some(index.clone()))?;
            let slice = staging.buffer.slice(..n4);
            let status: Arc<Mutex<Option<std::result::Result<(), wgpu::BufferAsyncError>>>> = Arc::default();
            let s2 = status.clone();
            self.scoped(stage, || {
                slice.map_async(wgpu::MapMode::Read, move |r| {
                    *s2.lock().unwrap_or_else(|p| p.into_inner()) = Some(r);
                })
            })?;
            // The copy is done: this poll only delivers the mapping.
            self.wait_for(stage, Some(index))?;
            match status.lock().unwrap_or_else(|p| p.into_inner()).take() {
                Some(Ok(())) => {}
                other => {
                    return Err(Error::Gpu { stage, what: format!("readback mapping failed: {other:?}") });
                }
            }
            {
                let view = slice
                    .get_mapped_range()
                    .map_err(|e| Error::Gpu { stage, what: format!("readback view: {e}") })?;
                out.extend_from_slice(&view[..n as usize]);
            }
            staging.buffer.unmap();
            done += n;
        }
        Ok(out)
    }

    /// Reads `count` Pod values from the start of `src`.
    pub(crate) fn read_pod<T: bytemuck::Pod>(
        &self,
        stage: &'static str,
        src: &GpuBuffer,
        count: usize,
    ) -> Result<Vec<T>> {
        let bytes = self.read(stage, src, 0, self.bytes_for::<T>(stage, count as u64)?)?;
        Ok(bytemuck::pod_collect_to_vec(&bytes))
    }

    /// Reads one Pod value from `offset` bytes into `src` (a multiple of 4).
    pub(crate) fn read_value<T: bytemuck::Pod>(
        &self,
        stage: &'static str,
        src: &GpuBuffer,
        offset: u64,
    ) -> Result<T> {
        let bytes = self.read(stage, src, offset, size_of::<T>() as u64)?;
        bytemuck::try_pod_read_unaligned(&bytes)
            .map_err(|e| Error::Internal { stage, what: format!("readback of {} bytes: {e}", bytes.len()) })
    }

    /// Workgroup count for `n` items at `per_group` items each.
    pub(crate) fn groups(n: u64, per_group: u64) -> u32 {
        n.div_ceil(per_group) as u32
    }
}
