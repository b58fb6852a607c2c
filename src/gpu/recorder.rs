//! Command batching. Dispatches are recorded into one pending encoder, inside one compute pass
//! while nothing else intervenes, and submitted together; a readback is the only forced sync.
//!
//! Kernel parameters of a batch live in a uniform arena: each dispatch appends its struct at an
//! aligned offset, and the arena is written once, just before the batch is submitted. The arena
//! grows in chunks, so a whole training step (thousands of dispatches) is still one submit.

use super::kernels::Kernel;
use super::pool::BufferPool;
use super::profile::{ProfileTiming, Profiler};
use std::sync::Arc;

/// Bytes of one arena chunk (a uniform buffer).
const UNIFORM_CHUNK_BYTES: u64 = 256 * 1024;
/// Chunks one batch may use before it is submitted early (64 x 256 KiB = 16 MiB of parameters,
/// about 65 000 dispatches at 256-byte alignment).
const MAX_UNIFORM_CHUNKS: usize = 64;

/// What a launcher tells an open profile about one dispatch: the floating-point operations
/// of a compute-bound kernel (2 per multiply-add; 0 for the memory-bound ones) and, for a profile
/// by shape, the problem shape it ran at (called only then).
pub(crate) struct Launch<'a> {
    pub flops: u64,
    pub shape: Option<&'a dyn Fn() -> String>,
}

/// Counters for the dispatch-overhead measurements.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct DispatchStats {
    pub dispatches: u64,
    pub submits: u64,
}

pub(crate) struct Recorder {
    encoder: Option<wgpu::CommandEncoder>,
    pass: Option<wgpu::ComputePass<'static>>,
    /// Host copy of each chunk's parameters for the pending batch.
    uniforms: Vec<Vec<u8>>,
    uniform_buffers: Vec<wgpu::Buffer>,
    /// The chunk being filled.
    current: usize,
    uniform_align: usize,
    /// Open the next pass with these timestamp writes (query set, begin index, end index).
    timed: Option<(wgpu::QuerySet, u32, u32)>,
    /// Set when a timed pass had to be closed before the timed region ended.
    pub(crate) timed_pass_broken: bool,
    pub(crate) stats: DispatchStats,
    pending: u64,
    /// Set while a profile is open (see `profile.rs`).
    pub(crate) profile: Option<Profiler>,
    /// Upload staging buffers the pending batch copies from (bucket, buffer), mapped again for
    /// reuse once it is submitted.
    uploads: Vec<(u64, wgpu::Buffer)>,
    pool: Arc<BufferPool>,
}

/// One storage binding: slot number, buffer, and the range of it (byte offset, bytes) the
/// kernel may see. The offset is a multiple of the adapter's storage offset alignment.
#[derive(Clone)]
pub struct Binding<'a> {
    pub slot: u32,
    pub buffer: &'a wgpu::Buffer,
    pub size: u64,
    pub offset: u64,
    /// The element type of a tensor's storage (`None` for a buffer that is not a tensor).
    pub dtype: Option<crate::dtype::Dtype>,
}

impl Recorder {
    pub(crate) fn new(device: &wgpu::Device, pool: Arc<BufferPool>) -> Self {
        let uniform_align = device.limits().min_uniform_buffer_offset_alignment.max(16) as usize;
        Self {
            encoder: None,
            pass: None,
            uniforms: Vec::new(),
            uniform_buffers: Vec::new(),
            current: 0,
            uniform_align,
            timed: None,
            timed_pass_broken: false,
            stats: DispatchStats::default(),
            pending: 0,
            profile: None,
            uploads: Vec::new(),
            pool,
        }
    }

    fn encoder(&mut self, device: &wgpu::Device) -> &mut wgpu::CommandEncoder {
        self.encoder.get_or_insert_with(|| {
            device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("batch") })
        })
    }

    /// The encoder with no compute pass open, for copies and query resolves.
    pub(crate) fn encoder_outside_pass(&mut self, device: &wgpu::Device) -> &mut wgpu::CommandEncoder {
        self.end_pass();
        self.encoder(device)
    }

    pub(crate) fn end_pass(&mut self) {
        if self.pass.take().is_none() {
            return;
        }
        match &mut self.profile {
            // A profiled run ends with its pass; the next dispatch opens a new one.
            Some(p) if p.timing == ProfileTiming::GpuTimestamps => {
                p.open = None;
                self.timed = None;
            }
            _ if self.timed.is_some() => self.timed_pass_broken = true,
            _ => {}
        }
    }

    /// Counts a dispatch in the open profile and starts a new timed run or wall-clock group when
    /// its row (family, or kernel) differs from the open one's. Runs before the dispatch touches
    /// the arena, since a wall-clock group boundary submits the batch.
    fn profile_dispatch(
        &mut self,
        device: &wgpu::Device,
        queue: &wgpu::Queue,
        kernel: &Kernel,
        storage: &[Binding<'_>],
        launch: &Launch<'_>,
    ) {
        let Some(p) = self.profile.as_mut() else {
            return;
        };
        let shape = if p.wants_shapes() { launch.shape.map(|f| f()) } else { None };
        let row = p.row_of(kernel.family, &kernel.name, shape);
        let c = p.counters(row);
        c.dispatches += 1;
        c.flops += launch.flops;
        let used: Vec<&Binding<'_>> = storage.iter().filter(|b| kernel.bindings.contains(&b.slot)).collect();
        for (i, b) in used.iter().enumerate() {
            if kernel.writable.contains(&b.slot) {
                c.bytes_written += b.size;
            } else if !used[..i]
                .iter()
                .any(|a| a.buffer == b.buffer && a.offset == b.offset && !kernel.writable.contains(&a.slot))
            {
                // A buffer bound to several read-only slots (a placeholder for an unused
                // input) is read once at most.
                c.bytes_read += b.size;
            }
        }
        let open = p.open;
        match p.timing {
            ProfileTiming::GpuTimestamps => {
                if open != Some(row) || self.pass.is_none() {
                    self.end_pass();
                    let p = self.profile.as_mut().expect("profiling");
                    self.timed = Some(p.next_run(device, row));
                }
            }
            ProfileTiming::Wall => {
                if open != Some(row) {
                    if open.is_some() {
                        self.flush(queue);
                        if let Err(e) = device.poll(wgpu::PollType::wait_indefinitely()) {
                            let p = self.profile.as_mut().expect("profiling");
                            p.error.get_or_insert_with(|| format!("waiting for the device: {e}"));
                        }
                    }
                    let p = self.profile.as_mut().expect("profiling");
                    p.close_group();
                    p.open = Some(row);
                }
            }
        }
    }

    /// Makes the next pass a timed one and opens it now.
    pub(crate) fn begin_timed_pass(
        &mut self,
        device: &wgpu::Device,
        queries: &wgpu::QuerySet,
        begin: u32,
        end: u32,
    ) {
        self.end_pass();
        self.timed = Some((queries.clone(), begin, end));
        self.pass_mut(device);
    }

    /// Closes the timed pass; returns whether the whole region ran inside it.
    pub(crate) fn end_timed_pass(&mut self) -> bool {
        self.pass = None;
        self.timed = None;
        !std::mem::take(&mut self.timed_pass_broken)
    }

    fn pass_mut(&mut self, device: &wgpu::Device) -> &mut wgpu::ComputePass<'static> {
        if self.pass.is_none() {
            let timed = self.timed.clone();
            let encoder = self.encoder(device);
            let timestamp_writes = timed.as_ref().map(|(q, b, e)| wgpu::ComputePassTimestampWrites {
                query_set: q,
                beginning_of_pass_write_index: Some(*b),
                end_of_pass_write_index: Some(*e),
            });
            let pass = encoder
                .begin_compute_pass(&wgpu::ComputePassDescriptor { label: Some("kernels"), timestamp_writes })
                .forget_lifetime();
            self.pass = Some(pass);
        }
        self.pass.as_mut().expect("pass just opened")
    }

    /// Appends parameters to the arena; returns (chunk, offset, size), or None when the batch
    /// has used every chunk it may.
    fn push_uniform(&mut self, device: &wgpu::Device, params: &[u8]) -> Option<(usize, u64, u64)> {
        let size = params.len().max(16).next_multiple_of(16);
        loop {
            if self.current == self.uniforms.len() {
                if self.current == MAX_UNIFORM_CHUNKS {
                    return None;
                }
                self.uniforms.push(Vec::new());
            }
            if self.current == self.uniform_buffers.len() {
                self.uniform_buffers.push(device.create_buffer(&wgpu::BufferDescriptor {
                    label: Some("kernel parameters"),
                    size: UNIFORM_CHUNK_BYTES,
                    usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
                    mapped_at_creation: false,
                }));
            }
            let chunk = &mut self.uniforms[self.current];
            let offset = chunk.len().next_multiple_of(self.uniform_align);
            if (offset + size) as u64 <= UNIFORM_CHUNK_BYTES {
                chunk.resize(offset, 0);
                chunk.extend_from_slice(params);
                chunk.resize(offset + size, 0);
                return Some((self.current, offset as u64, size as u64));
            }
            self.current += 1;
        }
    }

    #[allow(clippy::too_many_arguments)]
    pub(crate) fn dispatch(
        &mut self,
        device: &wgpu::Device,
        queue: &wgpu::Queue,
        kernel: &Kernel,
        params: &[u8],
        storage: &[Binding<'_>],
        groups: [u32; 3],
        launch: &Launch<'_>,
    ) {
        if self.profile.is_some() {
            self.profile_dispatch(device, queue, kernel, storage, launch);
        }
        let uses_params = kernel.bindings.contains(&0);
        let uniform = if uses_params {
            match self.push_uniform(device, params) {
                Some(slot) => Some(slot),
                None => {
                    self.flush(queue);
                    Some(self.push_uniform(device, params).expect("an empty arena holds one struct"))
                }
            }
        } else {
            None
        };
        let mut entries = Vec::with_capacity(kernel.bindings.len());
        if let Some((chunk, offset, size)) = uniform {
            entries.push(wgpu::BindGroupEntry {
                binding: 0,
                resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                    buffer: &self.uniform_buffers[chunk],
                    offset,
                    size: std::num::NonZeroU64::new(size),
                }),
            });
        }
        for b in storage.iter().filter(|b| kernel.bindings.contains(&b.slot)) {
            entries.push(wgpu::BindGroupEntry {
                binding: b.slot,
                resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                    buffer: b.buffer,
                    offset: b.offset,
                    size: std::num::NonZeroU64::new(b.size.max(16).next_multiple_of(16)),
                }),
            });
        }
        let bind_group = device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some(&kernel.name),
            layout: &kernel.layout,
            entries: &entries,
        });
        let pass = self.pass_mut(device);
        pass.set_pipeline(&kernel.pipeline);
        pass.set_bind_group(0, &bind_group, &[]);
        pass.dispatch_workgroups(groups[0], groups[1], groups[2]);
        self.stats.dispatches += 1;
        self.pending += 1;
    }

    /// Submits the pending batch; its submission index, `None` when nothing was pending.
    pub(crate) fn flush(&mut self, queue: &wgpu::Queue) -> Option<wgpu::SubmissionIndex> {
        self.end_pass();
        let encoder = self.encoder.take()?;
        for (chunk, buffer) in self.uniforms.iter_mut().zip(&self.uniform_buffers) {
            if !chunk.is_empty() {
                queue.write_buffer(buffer, 0, chunk);
                chunk.clear();
            }
        }
        self.current = 0;
        let index = queue.submit([encoder.finish()]);
        for (bucket, buffer) in self.uploads.drain(..) {
            self.pool.remap_upload(bucket, buffer);
        }
        self.stats.submits += 1;
        self.pending = 0;
        Some(index)
    }

    /// Records a copy of `size` bytes from the upload buffer `staging` (bucket `bucket`) to `dst`.
    pub(crate) fn copy_upload(
        &mut self,
        device: &wgpu::Device,
        bucket: u64,
        staging: wgpu::Buffer,
        dst: &wgpu::Buffer,
        size: u64,
    ) {
        self.encoder_outside_pass(device).copy_buffer_to_buffer(&staging, 0, dst, 0, size);
        self.uploads.push((bucket, staging));
    }

    pub(crate) fn pending(&self) -> u64 {
        self.pending
    }
}
