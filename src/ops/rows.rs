//! How the per-row kernels (softmax, layer norm) map rows to threads, chosen per adapter like
//! the matmul's kernel family.

use crate::error::Result;
use crate::gpu::{Gpu, grid_1d};
use std::sync::OnceLock;

/// The thread layout of a per-row kernel.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum RowKernel {
    /// One workgroup per row, a workgroup-memory reduction across its threads (GPUs).
    Workgroup,
    /// One thread per row, no barriers or cross-lane traffic (CPU adapters, whose SIMD lanes
    /// pay per lane for every load whatever the addresses).
    Thread,
}

/// Threads per workgroup of the one-thread-per-row entry points (ROWS_WG in the shaders).
const ROWS_WG: u32 = 64;

impl RowKernel {
    /// Environment variable that overrides the per-adapter choice: `workgroup` or `thread`.
    pub const ENV: &'static str = "DECISIONNCE_ROWS";

    /// Every variant by name.
    pub const NAMES: [(&'static str, Self); 2] = [("workgroup", Self::Workgroup), ("thread", Self::Thread)];

    pub fn parse(s: &str) -> Result<Self> {
        crate::ops::parse_variant("row kernel", s, &Self::NAMES)
    }
    /// The layout for this adapter (the environment override first).
    pub fn for_gpu(gpu: &Gpu) -> Self {
        static OVERRIDE: OnceLock<Option<RowKernel>> = OnceLock::new();
        let forced = super::env_override(&OVERRIDE, Self::ENV, Self::parse);
        forced.unwrap_or(if gpu.is_software() { Self::Thread } else { Self::Workgroup })
    }
    pub fn name(self) -> &'static str {
        crate::ops::variant_name(self, &Self::NAMES)
    }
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
