//! Per-kernel-family profiles of recorded work (`bench train --profile`, `bench clip --profile`).
//!
//! While a profile is open, each dispatch is counted against its kernel's family (the program
//! key up to its first `[` or `_`: `matmul_subgroup[..]` is `matmul`; conv2d's two gradients,
//! by entry point, are families of their own) with the bytes of the
//! storage bindings it binds. Time comes from GPU timestamps where the adapter has them: each run
//! of consecutive same-family dispatches gets its own compute pass whose begin and end are
//! written into a query set, resolved when the profile closes. Without timestamps (or when asked
//! for the wall clock) the batch is submitted and waited for at every change of family and the
//! host time of each group goes to its family: that changes the step (one submit per group), and
//! the time includes recording the group. When no profile is open a dispatch pays one `Option`
//! check.

use std::time::Instant;

/// The kernel families a dispatch is counted under, in table order; the last catches the rest.
pub const FAMILIES: [&str; 16] = [
    "matmul",
    "conv2d",
    "conv2d-data",
    "conv2d-weight",
    "batchnorm",
    "elementwise",
    "attention",
    "layernorm",
    "softmax",
    "infonce",
    "optim",
    "pool",
    "reduce",
    "concat",
    "embedding",
    "other",
];

/// The index in [`FAMILIES`] of the family a program key and entry point belong to.
pub(crate) fn family_of(key: &str, entry: &str) -> u8 {
    let stem = match key.split(['[', '_']).next().unwrap_or(key) {
        // One program holds conv2d's three GEMMs, whose speeds differ (each pass may have a
        // `_window` entry point too).
        "conv2d" if entry.contains("backward_data") => "conv2d-data",
        "conv2d" if entry.contains("backward_weight") => "conv2d-weight",
        stem => stem,
    };
    let last = FAMILIES.len() - 1;
    FAMILIES[..last].iter().position(|&f| f == stem).unwrap_or(last) as u8
}

/// How a profile's times were taken.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ProfileTiming {
    /// GPU timestamps around each run of same-family dispatches (one compute pass per run).
    GpuTimestamps,
    /// Host clock around record + submit + wait of each group of same-family dispatches.
    Wall,
}

/// What a profile's rows total: each kernel family, each kernel (program variant and entry
/// point, `matmul_subgroup[..]::matmul`) for finding which variant inside a family costs the
/// time, or each kernel at each launch shape, for finding which layer does. Per kernel (and per
/// shape), a timed run is a run of consecutive dispatches of one row.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum ProfileGrain {
    #[default]
    Family,
    Kernel,
    /// Each kernel at each problem shape its launcher states (a matmul's `batch x M x N x K`
    /// and transposes, a convolution's input, kernel and output channels, a norm's input,
    /// an elementwise op's output); launches that state none count under the kernel alone.
    Shape,
}

impl ProfileGrain {
    /// Whether the rows are kernels (with or without their shapes) rather than families.
    pub fn per_kernel(self) -> bool {
        self != ProfileGrain::Family
    }
}

/// One row's totals over a profile: a family's, or one kernel's (with its family).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct FamilyProfile {
    pub family: &'static str,
    /// The kernel this row totals, with [`ProfileGrain::Kernel`] and [`ProfileGrain::Shape`].
    pub kernel: Option<String>,
    /// The launch shape this row totals, with [`ProfileGrain::Shape`] (`None` for a kernel
    /// whose launcher states none).
    pub shape: Option<String>,
    pub dispatches: u64,
    /// Timed runs (passes with timestamps, or submitted groups on the wall clock).
    pub runs: u64,
    /// Bytes of the read-only storage bindings the dispatches bound.
    pub bytes_read: u64,
    /// Bytes of the read-write storage bindings the dispatches bound.
    pub bytes_written: u64,
    /// Floating-point operations the dispatches' launchers declared (2 per multiply-add of a
    /// GEMM-shaped kernel: matmul and the convolutions' passes); 0 for the memory-bound ones.
    pub flops: u64,
    pub ms: f64,
}

/// What a closed profile measured: the families that ran, in [`FAMILIES`] order (per kernel:
/// the kernels in the order they first ran).
#[derive(Clone, Debug)]
pub struct KernelProfile {
    pub timing: ProfileTiming,
    pub families: Vec<FamilyProfile>,
}

impl KernelProfile {
    pub fn dispatches(&self) -> u64 {
        self.families.iter().map(|f| f.dispatches).sum()
    }
    pub fn ms(&self) -> f64 {
        self.families.iter().map(|f| f.ms).sum()
    }
}

/// Timestamp queries per query set (wgpu's limit for one set).
pub(crate) const QUERIES_PER_SET: u32 = 4096;

#[derive(Default, Clone, Copy)]
pub(crate) struct Counters {
    pub dispatches: u64,
    pub runs: u64,
    pub bytes_read: u64,
    pub bytes_written: u64,
    pub flops: u64,
    pub ns: u128,
}

/// One row of an open profile: its family, its kernel and shape (finer grains), its totals.
struct Row {
    family: u8,
    kernel: Option<String>,
    shape: Option<String>,
    counters: Counters,
}

/// The recorder's state while a profile is open.
pub(crate) struct Profiler {
    pub timing: ProfileTiming,
    grain: ProfileGrain,
    rows: Vec<Row>,
    /// Per kernel: each kernel name's row (with its shape, per shape).
    kernel_rows: std::collections::HashMap<(String, Option<String>), u32>,
    /// Timestamps: the query sets, filled two queries per run, and each run's row.
    pub query_sets: Vec<wgpu::QuerySet>,
    run_rows: Vec<u32>,
    /// The row of the run (timed pass or wall-clock group) now open.
    pub open: Option<u32>,
    /// Wall clock: when the open group started.
    pub group_start: Instant,
    /// The first error of a wait on the wall clock, reported when the profile closes.
    pub error: Option<String>,
}

impl Profiler {
    pub fn new(timing: ProfileTiming, grain: ProfileGrain) -> Self {
        let rows = match grain {
            ProfileGrain::Family => (0..FAMILIES.len() as u8)
                .map(|family| Row { family, kernel: None, shape: None, counters: Counters::default() })
                .collect(),
            ProfileGrain::Kernel | ProfileGrain::Shape => Vec::new(),
        };
        Self {
            timing,
            grain,
            rows,
            kernel_rows: Default::default(),
            query_sets: Vec::new(),
            run_rows: Vec::new(),
            open: None,
            group_start: Instant::now(),
            error: None,
        }
    }

    /// Whether this profile's rows want each launch's shape.
    pub fn wants_shapes(&self) -> bool {
        self.grain == ProfileGrain::Shape
    }

    /// The row a dispatch of kernel `name` (of `family`) at launch shape `shape` counts under
    /// (the shape counts only per shape).
    pub fn row_of(&mut self, family: u8, name: &str, shape: Option<String>) -> u32 {
        if self.grain == ProfileGrain::Family {
            return u32::from(family);
        }
        let key = (name.to_string(), if self.wants_shapes() { shape } else { None });
        if let Some(&row) = self.kernel_rows.get(&key) {
            return row;
        }
        let row = self.rows.len() as u32;
        self.rows.push(Row {
            family,
            kernel: Some(key.0.clone()),
            shape: key.1.clone(),
            counters: Counters::default(),
        });
        self.kernel_rows.insert(key, row);
        row
    }

    pub fn counters(&mut self, row: u32) -> &mut Counters {
        &mut self.rows[row as usize].counters
    }

    /// Timed runs so far.
    pub fn runs(&self) -> usize {
        self.run_rows.len()
    }

    /// The query set and indices of the next timed run, creating a set when the last is full.
    pub fn next_run(&mut self, device: &wgpu::Device, row: u32) -> (wgpu::QuerySet, u32, u32) {
        let run = self.run_rows.len() as u32;
        let per_set = QUERIES_PER_SET / 2;
        if run.is_multiple_of(per_set) {
            self.query_sets.push(device.create_query_set(&wgpu::QuerySetDescriptor {
                label: Some("profile timestamps"),
                ty: wgpu::QueryType::Timestamp,
                count: QUERIES_PER_SET,
            }));
        }
        self.run_rows.push(row);
        self.counters(row).runs += 1;
        self.open = Some(row);
        let first = 2 * (run % per_set);
        (self.query_sets.last().expect("a set was just made").clone(), first, first + 1)
    }

    /// Closes the open wall-clock group, charging its time to its row.
    pub fn close_group(&mut self) {
        if let Some(row) = self.open.take() {
            let elapsed = self.group_start.elapsed().as_nanos();
            let c = self.counters(row);
            c.ns += elapsed;
            c.runs += 1;
        }
        self.group_start = Instant::now();
    }

    /// The totals, with `ms_per_run` (timestamps, in run order) added to the runs' rows.
    pub fn finish(mut self, ms_per_run: &[f64]) -> KernelProfile {
        let mut ms = vec![0.0f64; self.rows.len()];
        for (&row, &t) in self.run_rows.iter().zip(ms_per_run) {
            ms[row as usize] += t;
        }
        if self.timing == ProfileTiming::Wall {
            self.close_group();
            for (m, row) in ms.iter_mut().zip(&self.rows) {
                *m = row.counters.ns as f64 * 1e-6;
            }
        }
        let families = self
            .rows
            .into_iter()
            .zip(ms)
            .filter(|(row, _)| row.counters.dispatches > 0)
            .map(|(row, ms)| {
                let c = row.counters;
                FamilyProfile {
                    family: FAMILIES[row.family as usize],
                    kernel: row.kernel,
                    shape: row.shape,
                    dispatches: c.dispatches,
                    runs: c.runs,
                    bytes_read: c.bytes_read,
                    bytes_written: c.bytes_written,
                    flops: c.flops,
                    ms,
                }
            })
            .collect();
        KernelProfile { timing: self.timing, families }
    }
}

#[cfg(test)]
mod tests {
    use super::{FAMILIES, family_of};

    #[test]
    fn program_keys_map_to_their_family() {
        let name = |k: &str| FAMILIES[family_of(k, "main") as usize];
        assert_eq!(name("matmul_subgroup[l=8 ra=4 nb=2 ta=0 tb=1 av=1 bv=0]"), "matmul");
        assert_eq!(name("matmul_tiled[ta=0 tb=0 av=1 bv=1]"), "matmul");
        assert_eq!(name("conv2d_subgroup[l=8 ra=4 nb=2]"), "conv2d");
        assert_eq!(name("attention[d=64]"), "attention");
        assert_eq!(name("batchnorm[subgroup 8]"), "batchnorm");
        assert_eq!(name("infonce[vec4]"), "infonce");
        assert_eq!(name("elementwise"), "elementwise");
        assert_eq!(name("something_new"), "other");
        let conv = |entry: &str| FAMILIES[family_of("conv2d_subgroup[l=8 ra=4 nb=1]", entry) as usize];
        assert_eq!(conv("conv2d_forward"), "conv2d");
        assert_eq!(conv("conv2d_backward_data"), "conv2d-data");
        assert_eq!(conv("conv2d_forward_window"), "conv2d");
        assert_eq!(conv("conv2d_backward_data_window"), "conv2d-data");
        assert_eq!(conv("conv2d_backward_weight"), "conv2d-weight");
    }
}
