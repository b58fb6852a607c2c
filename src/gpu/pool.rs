//! Size-bucketed buffer pool. Tensors take a buffer from the pool and give it back when their
//! last user drops, so a training step reuses the same allocations step after step.
//!
//! Buckets are powers of two split in quarters (1, 1.25, 1.5, 1.75 x 2^k), so a buffer wastes at
//! most a fifth of its size. Every pooled buffer has STORAGE | COPY_SRC | COPY_DST usage.
//!
//! The host's staging buffers come from the same buckets, in free lists of their own: uploads
//! (MAP_WRITE | COPY_SRC, handed out mapped; after the submit that copies from one it is mapped
//! again and rejoins its list when the device is done with it) and readbacks (MAP_READ |
//! COPY_DST, returned unmapped after the read), so a step's batch upload and loss readback reuse
//! earlier steps' buffers.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

/// Counters that tests and benchmarks read to see what the pool did.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct PoolStats {
    /// Bytes held by live tensors right now.
    pub live_bytes: u64,
    /// The most `live_bytes` has been since the last `BufferPool::reset_peak`.
    pub peak_live_bytes: u64,
    /// Bytes of all buffers the pool owns, live or free.
    pub reserved_bytes: u64,
    /// Buffers created on the device.
    pub created: u64,
    /// Requests served from the free lists.
    pub reused: u64,
    /// Upload and readback staging buffers created on the device.
    pub staging_created: u64,
}

pub(crate) struct BufferPool {
    device: wgpu::Device,
    state: Mutex<PoolState>,
}

#[derive(Default)]
struct PoolState {
    free: HashMap<u64, Vec<wgpu::Buffer>>,
    /// Upload staging buffers, mapped for writing.
    uploads: HashMap<u64, Vec<wgpu::Buffer>>,
    /// Readback staging buffers, unmapped.
    readbacks: HashMap<u64, Vec<wgpu::Buffer>>,
    /// Bytes of the free staging buffers.
    staging_free: u64,
    stats: PoolStats,
}

/// Bytes of free staging buffers kept: past it the free ones are all dropped, so that one-off
/// transfers (a model's weights) do not stay reserved, while a step's few, reused every step,
/// soon come back.
const STAGING_FREE_BYTES: u64 = 256 << 20;

impl PoolState {
    /// Keeps a free staging buffer in the uploads' or the readbacks' list.
    fn keep_staging(&mut self, upload: bool, bucket: u64, buffer: wgpu::Buffer) {
        if self.staging_free + bucket > STAGING_FREE_BYTES {
            self.uploads.clear();
            self.readbacks.clear();
            self.staging_free = 0;
            if bucket > STAGING_FREE_BYTES {
                return;
            }
        }
        let lists = if upload { &mut self.uploads } else { &mut self.readbacks };
        lists.entry(bucket).or_default().push(buffer);
        self.staging_free += bucket;
    }
}

/// A pooled device buffer; returns to its pool on drop.
pub struct PooledBuffer {
    buffer: Option<wgpu::Buffer>,
    bucket: u64,
    pool: Arc<BufferPool>,
}

impl PooledBuffer {
    pub fn buffer(&self) -> &wgpu::Buffer {
        self.buffer.as_ref().expect("buffer present until drop")
    }
    /// The bucket size in bytes (at least what was asked for).
    pub fn capacity(&self) -> u64 {
        self.bucket
    }
}

impl Drop for PooledBuffer {
    fn drop(&mut self) {
        if let Some(buffer) = self.buffer.take() {
            self.pool.release(self.bucket, buffer);
        }
    }
}

/// The bucket a request of `bytes` bytes is served from.
pub(crate) fn bucket_size(bytes: u64) -> u64 {
    let bytes = bytes.max(256);
    let k = 63 - bytes.leading_zeros() as u64; // 2^k <= bytes < 2^(k+1)
    let base = 1u64 << k;
    if bytes == base {
        return base;
    }
    let quarter = base / 4;
    let steps = (bytes - base).div_ceil(quarter);
    base + steps * quarter
}

impl BufferPool {
    pub(crate) fn new(device: wgpu::Device) -> Arc<Self> {
        Arc::new(Self { device, state: Mutex::new(PoolState::default()) })
    }

    pub(crate) fn acquire(self: &Arc<Self>, bytes: u64) -> PooledBuffer {
        let bucket = bucket_size(bytes);
        let mut st = self.state.lock().unwrap_or_else(|e| e.into_inner());
        let reused = st.free.get_mut(&bucket).and_then(|v| v.pop());
        let buffer = match reused {
            Some(b) => {
                st.stats.reused += 1;
                b
            }
            None => {
                st.stats.created += 1;
                st.stats.reserved_bytes += bucket;
                self.device.create_buffer(&wgpu::BufferDescriptor {
                    label: Some("pooled"),
                    size: bucket,
                    usage: wgpu::BufferUsages::STORAGE
                        | wgpu::BufferUsages::COPY_SRC
                        | wgpu::BufferUsages::COPY_DST,
                    mapped_at_creation: false,
                })
            }
        };
        st.stats.live_bytes += bucket;
        st.stats.peak_live_bytes = st.stats.peak_live_bytes.max(st.stats.live_bytes);
        PooledBuffer { buffer: Some(buffer), bucket, pool: Arc::clone(self) }
    }

    fn release(&self, bucket: u64, buffer: wgpu::Buffer) {
        let mut st = self.state.lock().unwrap_or_else(|e| e.into_inner());
        st.stats.live_bytes -= bucket;
        st.free.entry(bucket).or_default().push(buffer);
    }

    /// An upload staging buffer of at least `bytes`, mapped for writing: (bucket, buffer).
    pub(crate) fn acquire_upload(&self, bytes: u64) -> (u64, wgpu::Buffer) {
        self.acquire_staging(bytes, true)
    }

    /// A readback staging buffer of at least `bytes`, unmapped: (bucket, buffer).
    pub(crate) fn acquire_readback(&self, bytes: u64) -> (u64, wgpu::Buffer) {
        self.acquire_staging(bytes, false)
    }

    fn acquire_staging(&self, bytes: u64, upload: bool) -> (u64, wgpu::Buffer) {
        let bucket = bucket_size(bytes);
        let mut st = self.state.lock().unwrap_or_else(|e| e.into_inner());
        let list = if upload { &mut st.uploads } else { &mut st.readbacks };
        if let Some(b) = list.get_mut(&bucket).and_then(|v| v.pop()) {
            st.staging_free -= bucket;
            return (bucket, b);
        }
        st.stats.staging_created += 1;
        let usage = match upload {
            true => wgpu::BufferUsages::MAP_WRITE | wgpu::BufferUsages::COPY_SRC,
            false => wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
        };
        let label = Some(if upload { "upload" } else { "readback" });
        (
            bucket,
            self.device.create_buffer(&wgpu::BufferDescriptor {
                label,
                size: bucket,
                usage,
                mapped_at_creation: upload,
            }),
        )
    }

    /// Gives back a readback buffer after its read (unmapped).
    pub(crate) fn release_readback(&self, bucket: u64, buffer: wgpu::Buffer) {
        self.state.lock().unwrap_or_else(|e| e.into_inner()).keep_staging(false, bucket, buffer);
    }

    /// Maps an upload buffer whose copy has been submitted for writing again; it rejoins the free
    /// list once the device is done with it (a failed map drops it).
    pub(crate) fn remap_upload(self: &Arc<Self>, bucket: u64, buffer: wgpu::Buffer) {
        let pool = Arc::downgrade(self);
        let mapped = buffer.clone();
        buffer.map_async(wgpu::MapMode::Write, .., move |r| {
            if let (Ok(()), Some(pool)) = (r, pool.upgrade()) {
                pool.state.lock().unwrap_or_else(|e| e.into_inner()).keep_staging(true, bucket, mapped);
            }
        });
    }

    pub(crate) fn stats(&self) -> PoolStats {
        self.state.lock().unwrap_or_else(|e| e.into_inner()).stats
    }

    pub(crate) fn reset_peak(&self) {
        let mut st = self.state.lock().unwrap_or_else(|e| e.into_inner());
        st.stats.peak_live_bytes = st.stats.live_bytes;
    }

    /// Destroys every free buffer (live ones are untouched).
    pub(crate) fn trim(&self) {
        let mut st = self.state.lock().unwrap_or_else(|e| e.into_inner());
        let freed: u64 = st.free.iter().map(|(b, v)| b * v.len() as u64).sum();
        st.free.clear();
        st.stats.reserved_bytes -= freed;
        st.uploads.clear();
        st.readbacks.clear();
        st.staging_free = 0;
    }
}

#[cfg(test)]
mod tests {
    use super::bucket_size;

    #[test]
    fn buckets_cover_requests_with_bounded_waste() {
        assert_eq!(bucket_size(1), 256);
        assert_eq!(bucket_size(256), 256);
        assert_eq!(bucket_size(257), 320);
        assert_eq!(bucket_size(1024), 1024);
        assert_eq!(bucket_size(1025), 1280);
        for bytes in [300u64, 999, 4097, 65_537, 1 << 20, (1 << 20) + 1, 123_456_789] {
            let b = bucket_size(bytes);
            assert!(b >= bytes && b <= bytes + bytes / 4 + 64, "{bytes} -> {b}");
            assert_eq!(b % 64, 0);
        }
    }
}
