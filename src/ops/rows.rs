//! How the per-row kernels (softmax, layer norm) map rows to threads, chosen per adapter like
//! the matmul's kernel family.

use crate::gpu::family::kernel_family;
use crate::gpu::grid_1d;

kernel_family! {
    /// The thread layout of a per-row kernel.
    pub enum RowKernel {
        /// One workgroup per row, a workgroup-memory reduction across its threads (GPUs).
        Workgroup = "workgroup",
        /// One thread per row, no barriers or cross-lane traffic (CPU adapters, whose SIMD lanes
        /// pay per lane for every load whatever the addresses).
        Thread = "thread",
    }
    op: "row kernel", env: "DECISIONNCE_ROWS", gpu: Workgroup, cpu: Thread,
}

/// Threads per workgroup of the one-thread-per-row entry points (ROWS_WG in the shaders).
const ROWS_WG: u32 = 64;

impl RowKernel {
    /// The entry point of `base` (e.g. "softmax_forward") for this layout.
    pub(crate) fn entry(self, base: &'static str) -> String {
        match self {
            Self::Workgroup => base.to_string(),
            Self::Thread => format!("{base}_rows"),
        }
    }
    /// The grid for `rows` rows; the kernels rebuild the row as wg.x + wg.y * groups_x (times
    /// ROWS_WG threads for `Thread`), so the second element goes into the params.
    pub(crate) fn grid(self, rows: usize) -> [u32; 3] {
        match self {
            Self::Workgroup => grid_1d(rows, 1),
            Self::Thread => grid_1d(rows, ROWS_WG),
        }
    }
}
