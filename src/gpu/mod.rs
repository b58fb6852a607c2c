//! The device: adapter choice, buffer pool, pipeline cache, command batching and readback.

pub mod adapter;
pub mod family;
mod kernels;
pub mod pool;
pub mod profile;
mod recorder;
pub mod software;
pub mod template;

pub use adapter::{AdapterChoice, SOFTWARE_ADAPTER_PACKAGES};
pub use kernels::{Kernel, ShaderSource, parse_and_validate};
pub use pool::{PoolStats, PooledBuffer};
pub use profile::{FamilyProfile, KernelProfile, ProfileGrain, ProfileTiming};
pub use recorder::{Binding, DispatchStats};
pub use template::Template;

use crate::error::{Error, Result};
use std::collections::HashMap;
use std::sync::{Arc, Mutex, MutexGuard};

/// Device features the engine reports and uses where present.
pub const ENGINE_FEATURES: [(wgpu::Features, &str); 3] = [
    (wgpu::Features::SHADER_F16, "SHADER_F16"),
    (wgpu::Features::SUBGROUP, "SUBGROUP"),
    (wgpu::Features::TIMESTAMP_QUERY, "TIMESTAMP_QUERY"),
];

/// A handle to the compute device. Cheap to clone; every tensor holds one.
#[derive(Clone)]
pub struct Gpu {
    shared: Arc<Shared>,
}

struct Shared {
    device: wgpu::Device,
    queue: wgpu::Queue,
    info: wgpu::AdapterInfo,
    adapter_features: wgpu::Features,
    /// The adapter's cooperative-matrix configurations (matrix units), where it has the feature.
    cooperative_matrix: Vec<wgpu::CooperativeMatrixProperties>,
    limits: wgpu::Limits,
    note: Option<String>,
    pool: Arc<pool::BufferPool>,
    kernels: Mutex<HashMap<String, Arc<Kernel>>>,
    recorder: Mutex<recorder::Recorder>,
    /// The first uncaptured device error since the last sync point.
    error: Arc<Mutex<Option<String>>>,
}

/// A wgpu instance, with the software adapter's vector width chosen first
/// ([`software::prefer_wide_vectors`]).
pub(crate) fn new_instance() -> wgpu::Instance {
    software::prefer_wide_vectors();
    wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle_from_env())
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

impl Gpu {
    /// Opens a device on the adapter `choice` selects (see [`AdapterChoice`]).
    pub fn new(choice: AdapterChoice) -> Result<Self> {
        let instance = new_instance();
        let adapters = adapter::enumerate(&instance);
        let infos: Vec<_> = adapters.iter().map(|a| a.get_info()).collect();
        let (index, note) = adapter::choose(&infos, choice)?;
        let adapter = &adapters[index];
        let info = infos[index].clone();
        let wanted = wgpu::Features::TIMESTAMP_QUERY | wgpu::Features::SUBGROUP | wgpu::Features::SHADER_F16;
        let features = adapter.features() & wanted;
        let limits = adapter.limits();
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("decisionnce"),
            required_features: features,
            required_limits: limits.clone(),
            experimental_features: wgpu::ExperimentalFeatures::disabled(),
            memory_hints: wgpu::MemoryHints::Performance,
            trace: wgpu::Trace::Off,
        }))
        .map_err(|e| Error::Device { adapter: info.name.clone(), reason: e.to_string() })?;
        let error = Arc::new(Mutex::new(None::<String>));
        let sink = Arc::clone(&error);
        device.on_uncaptured_error(Arc::new(move |e: wgpu::Error| {
            let mut slot = lock(&sink);
            if slot.is_none() {
                *slot = Some(e.to_string());
            }
        }));
        // Reported only (`info`): no kernel runs on matrix units yet, so the feature stays off.
        let cooperative_matrix =
            if adapter.features().contains(wgpu::Features::EXPERIMENTAL_COOPERATIVE_MATRIX) {
                adapter.cooperative_matrix_properties()
            } else {
                Vec::new()
            };
        let pool = pool::BufferPool::new(device.clone());
        let recorder = recorder::Recorder::new(&device, Arc::clone(&pool));
        Ok(Self {
            shared: Arc::new(Shared {
                pool,
                device,
                queue,
                info,
                adapter_features: adapter.features(),
                cooperative_matrix,
                limits,
                note,
                kernels: Mutex::new(HashMap::new()),
                recorder: Mutex::new(recorder),
                error,
            }),
        })
    }

    /// Opens the adapter named by `DECISIONNCE_ADAPTER` (default `auto`).
    pub fn from_env() -> Result<Self> {
        Self::new(AdapterChoice::from_env()?)
    }

    pub fn adapter_info(&self) -> &wgpu::AdapterInfo {
        &self.shared.info
    }
    /// One line naming the adapter, its backend, type and driver.
    pub fn adapter_description(&self) -> String {
        adapter::describe(&self.shared.info)
    }
    /// Whether this is the software adapter (lavapipe or similar).
    pub fn is_software(&self) -> bool {
        adapter::is_software(&self.shared.info)
    }
    /// Set when `auto` fell back to the software adapter: the line to show the user.
    pub fn fallback_note(&self) -> Option<&str> {
        self.shared.note.as_deref()
    }
    pub fn limits(&self) -> &wgpu::Limits {
        &self.shared.limits
    }
    /// The byte multiple a storage binding's offset must be (the adapter's alignment, at least
    /// the 16-byte granule bindings are sized in).
    pub fn storage_offset_alignment(&self) -> u64 {
        u64::from(self.shared.limits.min_storage_buffer_offset_alignment.max(16))
    }
    /// What the adapter offers (the device enables only what the engine uses).
    pub fn adapter_features(&self) -> wgpu::Features {
        self.shared.adapter_features
    }
    pub fn features(&self) -> wgpu::Features {
        self.shared.device.features()
    }
    /// The cooperative-matrix configurations the adapter offers (empty without
    /// `EXPERIMENTAL_COOPERATIVE_MATRIX`).
    pub fn cooperative_matrix_properties(&self) -> &[wgpu::CooperativeMatrixProperties] {
        &self.shared.cooperative_matrix
    }
    /// The subgroup width when the device has subgroups of one fixed size.
    pub fn fixed_subgroup_size(&self) -> Option<u32> {
        let info = &self.shared.info;
        (self.features().contains(wgpu::Features::SUBGROUP)
            && info.subgroup_min_size == info.subgroup_max_size
            && info.subgroup_min_size > 0)
            .then_some(info.subgroup_min_size)
    }
    /// Whether the device runs f16 arithmetic in shaders (`SHADER_F16`): the f16 kernel variants
    /// need it; f16 storage and the casts to and from it do not.
    pub fn supports_f16(&self) -> bool {
        self.features().contains(wgpu::Features::SHADER_F16)
    }
    /// An error naming `op` unless the device runs f16 shaders.
    pub fn require_f16(&self, op: &'static str) -> Result<()> {
        if self.supports_f16() {
            return Ok(());
        }
        Err(Error::invalid(
            op,
            format!(
                "f16 kernels need the SHADER_F16 feature, which adapter '{}' does not offer (use f32)",
                self.shared.info.name
            ),
        ))
    }
    pub fn has_timestamps(&self) -> bool {
        self.features().contains(wgpu::Features::TIMESTAMP_QUERY)
    }
    pub fn device(&self) -> &wgpu::Device {
        &self.shared.device
    }
    pub fn queue(&self) -> &wgpu::Queue {
        &self.shared.queue
    }

    pub fn pool_stats(&self) -> PoolStats {
        self.shared.pool.stats()
    }
    pub fn reset_peak_memory(&self) {
        self.shared.pool.reset_peak()
    }
    /// Frees the pool's idle buffers.
    pub fn trim_pool(&self) {
        self.shared.pool.trim()
    }
    pub fn dispatch_stats(&self) -> DispatchStats {
        lock(&self.shared.recorder).stats
    }

    /// A buffer of at least `bytes` bytes from the pool, checked against the binding limit.
    pub(crate) fn alloc(&self, bytes: u64, what: &dyn Fn() -> String) -> Result<PooledBuffer> {
        let limit =
            self.shared.limits.max_storage_buffer_binding_size.min(self.shared.limits.max_buffer_size);
        if bytes > limit {
            return Err(Error::TooLarge { what: what(), bytes, limit });
        }
        Ok(self.shared.pool.acquire(bytes))
    }

    /// The cached pipeline for `entry` of `source`, compiled on first use.
    pub fn kernel(&self, source: &ShaderSource, entry: &str) -> Result<Arc<Kernel>> {
        self.generated_kernel(&source.key, entry, || source.clone())
    }

    /// The cached pipeline for `entry` of the program named `key`; on first use `generate`
    /// writes the program (whose key must be `key`) and it is compiled. This is the one cache
    /// of generated programs: a launch costs a key, not a source.
    pub fn generated_kernel(
        &self,
        key: &str,
        entry: &str,
        generate: impl FnOnce() -> ShaderSource,
    ) -> Result<Arc<Kernel>> {
        let key = format!("{key}::{entry}");
        if let Some(k) = lock(&self.shared.kernels).get(&key) {
            return Ok(Arc::clone(k));
        }
        // Generate and compile outside the lock: first use of a pipeline can take a while.
        let source = generate();
        debug_assert_eq!(key, format!("{}::{entry}", source.key), "a generated program's key");
        let kernel = Arc::new(kernels::compile(&self.shared.device, &source, entry)?);
        Ok(Arc::clone(lock(&self.shared.kernels).entry(key).or_insert(kernel)))
    }

    /// Records one dispatch into the pending batch.
    pub fn dispatch(
        &self,
        kernel: &Kernel,
        params: &[u8],
        storage: &[Binding<'_>],
        groups: [u32; 3],
    ) -> Result<()> {
        self.dispatch_counted(kernel, params, storage, groups, 0)
    }

    /// [`Self::dispatch`] of a compute-bound kernel that does `flops` floating-point operations
    /// (2 per multiply-add), which an open profile adds to the kernel's row for its GFLOP/s.
    pub fn dispatch_counted(
        &self,
        kernel: &Kernel,
        params: &[u8],
        storage: &[Binding<'_>],
        groups: [u32; 3],
        flops: u64,
    ) -> Result<()> {
        self.dispatch_launch(kernel, params, storage, groups, recorder::Launch { flops, shape: None })
    }

    /// [`Self::dispatch_counted`] that also names the launch's problem shape (`shape`, called
    /// only while a profile by shape is open: [`ProfileGrain::Shape`]), so a profile can tell
    /// which layer of a model a kernel's time went to.
    pub fn dispatch_shaped(
        &self,
        kernel: &Kernel,
        params: &[u8],
        storage: &[Binding<'_>],
        groups: [u32; 3],
        flops: u64,
        shape: &dyn Fn() -> String,
    ) -> Result<()> {
        self.dispatch_launch(kernel, params, storage, groups, recorder::Launch { flops, shape: Some(shape) })
    }

    fn dispatch_launch(
        &self,
        kernel: &Kernel,
        params: &[u8],
        storage: &[Binding<'_>],
        groups: [u32; 3],
        launch: recorder::Launch<'_>,
    ) -> Result<()> {
        kernel.check_params(params)?;
        kernel.check_dtypes(storage)?;
        for &slot in kernel.bindings.iter().filter(|&&s| s != 0) {
            if !storage.iter().any(|b| b.slot == slot) {
                return Err(Error::Gpu(format!(
                    "kernel {} uses binding {slot}, which the launch did not supply",
                    kernel.name
                )));
            }
        }
        let max = self.shared.limits.max_compute_workgroups_per_dimension;
        if groups.iter().any(|&g| g > max) {
            return Err(Error::Gpu(format!(
                "kernel {}: grid {groups:?} exceeds the adapter's {max} workgroups per dimension",
                kernel.name
            )));
        }
        if groups.contains(&0) {
            return Ok(());
        }
        let mut recorder = lock(&self.shared.recorder);
        recorder.dispatch(&self.shared.device, &self.shared.queue, kernel, params, storage, groups, &launch);
        Ok(())
    }

    /// Submits the pending batch without waiting for it.
    pub fn flush(&self) {
        lock(&self.shared.recorder).flush(&self.shared.queue);
    }

    /// Submits the pending batch and waits until the device is idle.
    pub fn sync(&self) -> Result<()> {
        self.flush();
        self.shared
            .device
            .poll(wgpu::PollType::wait_indefinitely())
            .map_err(|e| Error::Gpu(format!("waiting for the device: {e}")))?;
        self.take_error()
    }

    fn take_error(&self) -> Result<()> {
        match lock(&self.shared.error).take() {
            Some(e) => Err(Error::Gpu(e)),
            None => Ok(()),
        }
    }

    /// Number of dispatches recorded but not yet submitted.
    pub fn pending_dispatches(&self) -> u64 {
        lock(&self.shared.recorder).pending()
    }

    /// Records a host-to-device copy into the pending batch (ordered with the recorded kernels).
    pub(crate) fn upload(&self, dst: &wgpu::Buffer, data: &[u8]) -> Result<()> {
        if data.is_empty() {
            return Ok(());
        }
        let size = (data.len() as u64).next_multiple_of(wgpu::COPY_BUFFER_ALIGNMENT);
        let (bucket, staging) = self.shared.pool.acquire_upload(size);
        {
            let mut view = staging
                .slice(..size)
                .get_mapped_range_mut()
                .map_err(|e| Error::Gpu(format!("mapping an upload buffer: {e}")))?;
            view.slice(..data.len()).copy_from_slice(data);
        }
        staging.unmap();
        let mut rec = lock(&self.shared.recorder);
        rec.copy_upload(&self.shared.device, bucket, staging, dst, size);
        Ok(())
    }

    /// Copies `bytes` bytes of `src` to the host: submits the batch and waits (the one sync point).
    pub(crate) fn read(&self, src: &wgpu::Buffer, bytes: u64) -> Result<Vec<u8>> {
        self.read_later(src, bytes)?.wait()
    }

    /// Starts copying `bytes` bytes of `src` to the host: the copy joins the pending batch,
    /// which is submitted now, and the returned read waits for that submission only. Work
    /// recorded meanwhile is not submitted, so the host can record the next step while the
    /// device runs this one.
    pub(crate) fn read_later(&self, src: &wgpu::Buffer, bytes: u64) -> Result<PendingRead> {
        if bytes == 0 {
            return Ok(PendingRead {
                gpu: self.clone(),
                readback: None,
                submission: None,
                bytes: 0,
                mapped: None,
            });
        }
        let size = bytes.next_multiple_of(wgpu::COPY_BUFFER_ALIGNMENT);
        let (bucket, readback) = self.shared.pool.acquire_readback(size);
        let submission = {
            let mut rec = lock(&self.shared.recorder);
            rec.encoder_outside_pass(&self.shared.device).copy_buffer_to_buffer(src, 0, &readback, 0, size);
            rec.flush(&self.shared.queue)
        };
        let (tx, rx) = std::sync::mpsc::channel();
        readback.map_async(wgpu::MapMode::Read, ..size, move |r| {
            let _ = tx.send(r);
        });
        Ok(PendingRead {
            gpu: self.clone(),
            readback: Some((bucket, readback)),
            submission,
            bytes,
            mapped: Some(rx),
        })
    }

    /// Runs `region` `reps` times, each inside its own timestamped compute pass, and returns the
    /// GPU time of each repetition in milliseconds. `None` when the adapter has no timestamp
    /// queries or the region recorded something other than dispatches (then time it on the host).
    pub fn time_region(&self, reps: u32, mut region: impl FnMut() -> Result<()>) -> Result<Option<Vec<f64>>> {
        if !self.has_timestamps() || reps == 0 || lock(&self.shared.recorder).profile.is_some() {
            return Ok(None);
        }
        let device = &self.shared.device;
        let count = 2 * reps;
        let queries = device.create_query_set(&wgpu::QuerySetDescriptor {
            label: Some("bench timestamps"),
            ty: wgpu::QueryType::Timestamp,
            count,
        });
        let mut whole = true;
        for i in 0..reps {
            lock(&self.shared.recorder).begin_timed_pass(device, &queries, 2 * i, 2 * i + 1);
            region()?;
            whole &= lock(&self.shared.recorder).end_timed_pass();
        }
        let bytes = 8 * count as u64;
        let resolve = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("timestamps"),
            size: bytes,
            usage: wgpu::BufferUsages::QUERY_RESOLVE | wgpu::BufferUsages::COPY_SRC,
            mapped_at_creation: false,
        });
        {
            let mut rec = lock(&self.shared.recorder);
            rec.encoder_outside_pass(device).resolve_query_set(&queries, 0..count, &resolve, 0);
        }
        let raw = self.read(&resolve, bytes)?;
        if !whole {
            return Ok(None);
        }
        let ticks: &[u64] = bytemuck::cast_slice(&raw);
        let period_ns = self.shared.queue.get_timestamp_period() as f64;
        Ok(Some(ticks.chunks_exact(2).map(|t| t[1].saturating_sub(t[0]) as f64 * period_ns * 1e-6).collect()))
    }
}

impl Gpu {
    /// Opens a profile of the dispatches recorded from now on (see [`profile`]): timed with GPU
    /// timestamps where the adapter has them, unless `wall_clock`. Returns how it will be timed.
    /// Submits what is pending first, so the profile holds only what follows.
    pub fn begin_profile(&self, wall_clock: bool) -> Result<ProfileTiming> {
        self.begin_profile_by(wall_clock, ProfileGrain::Family)
    }

    /// [`Gpu::begin_profile`] with rows per family or per kernel.
    pub fn begin_profile_by(&self, wall_clock: bool, grain: ProfileGrain) -> Result<ProfileTiming> {
        self.sync()?;
        let timing = if self.has_timestamps() && !wall_clock {
            ProfileTiming::GpuTimestamps
        } else {
            ProfileTiming::Wall
        };
        let mut rec = lock(&self.shared.recorder);
        if rec.profile.is_some() {
            return Err(Error::Gpu("a profile is already open on this device".into()));
        }
        rec.profile = Some(profile::Profiler::new(timing, grain));
        Ok(timing)
    }

    /// Closes the open profile: waits for the recorded work and returns its per-family totals.
    pub fn end_profile(&self) -> Result<KernelProfile> {
        let device = &self.shared.device;
        let profiler = {
            let mut rec = lock(&self.shared.recorder);
            rec.end_pass();
            rec.flush(&self.shared.queue);
            rec.profile.take().ok_or_else(|| Error::Gpu("no profile is open on this device".into()))?
        };
        self.sync()?;
        if let Some(e) = &profiler.error {
            return Err(Error::Gpu(e.clone()));
        }
        let runs = profiler.runs() as u64;
        if runs == 0 {
            return Ok(profiler.finish(&[]));
        }
        let per_set = u64::from(profile::QUERIES_PER_SET);
        let set_bytes = 8 * per_set;
        let bytes = set_bytes * profiler.query_sets.len() as u64;
        let resolve = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("profile timestamps"),
            size: bytes,
            usage: wgpu::BufferUsages::QUERY_RESOLVE | wgpu::BufferUsages::COPY_SRC,
            mapped_at_creation: false,
        });
        {
            let mut rec = lock(&self.shared.recorder);
            let encoder = rec.encoder_outside_pass(device);
            for (k, set) in profiler.query_sets.iter().enumerate() {
                let used = (2 * runs).saturating_sub(k as u64 * per_set).min(per_set) as u32;
                encoder.resolve_query_set(set, 0..used, &resolve, k as u64 * set_bytes);
            }
        }
        let raw = self.read(&resolve, bytes)?;
        let ticks: &[u64] = bytemuck::cast_slice(&raw);
        let period_ns = f64::from(self.shared.queue.get_timestamp_period());
        let ms: Vec<f64> = ticks[..2 * runs as usize]
            .chunks_exact(2)
            .map(|t| t[1].saturating_sub(t[0]) as f64 * period_ns * 1e-6)
            .collect();
        Ok(profiler.finish(&ms))
    }
}

/// A copy to the host that was submitted and is waited for later ([`Gpu::read_later`]).
pub(crate) struct PendingRead {
    gpu: Gpu,
    /// The pool's readback buffer (bucket, buffer), given back after the read.
    readback: Option<(u64, wgpu::Buffer)>,
    submission: Option<wgpu::SubmissionIndex>,
    bytes: u64,
    mapped: Option<std::sync::mpsc::Receiver<std::result::Result<(), wgpu::BufferAsyncError>>>,
}

impl PendingRead {
    /// Waits for the copy's submission (not for work submitted after it) and returns the bytes.
    pub(crate) fn wait(self) -> Result<Vec<u8>> {
        let (Some((bucket, readback)), Some(rx)) = (&self.readback, &self.mapped) else {
            return Ok(Vec::new());
        };
        self.gpu
            .shared
            .device
            .poll(wgpu::PollType::Wait { submission_index: self.submission.clone(), timeout: None })
            .map_err(|e| Error::Gpu(format!("waiting for the device: {e}")))?;
        self.gpu.take_error()?;
        rx.recv()
            .map_err(|_| Error::Gpu("buffer map callback never ran".into()))?
            .map_err(|e| Error::Gpu(format!("mapping a readback buffer: {e}")))?;
        let mapped = self.bytes.next_multiple_of(wgpu::COPY_BUFFER_ALIGNMENT);
        let view = readback
            .get_mapped_range(..mapped)
            .map_err(|e| Error::Gpu(format!("reading a mapped buffer: {e}")))?;
        let out = view[..self.bytes as usize].to_vec();
        drop(view);
        readback.unmap();
        self.gpu.shared.pool.release_readback(*bucket, readback.clone());
        Ok(out)
    }
}

/// Workgroup counts for `n` threads in groups of `wg`, spread over x and y so that no dimension
/// exceeds the 65535 limit every adapter has. Kernels rebuild the linear index from both.
pub fn grid_1d(n: usize, wg: u32) -> [u32; 3] {
    let groups = n.div_ceil(wg as usize) as u64;
    if groups <= 65535 {
        [groups as u32, 1, 1]
    } else {
        let y = groups.div_ceil(65535);
        [groups.div_ceil(y) as u32, y as u32, 1]
    }
}
