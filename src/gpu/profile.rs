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
        // One program holds conv2d's three GEMMs, whose speeds differ.
        "conv2d" if entry.ends_with("backward_data") => "conv2d-data",
        "conv2d" if entry.ends_with("backward_weight") => "conv2d-weight",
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

/// One family's totals over a profile.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct FamilyProfile {
    pub family: &'static str,
    pub dispatches: u64,
    /// Timed runs (passes with timestamps, or submitted groups on the wall clock).
    pub runs: u64,
    /// Bytes of the read-only storage bindings the dispatches bound.
    pub bytes_read: u64,
    /// Bytes of the read-write storage bindings the dispatches bound.
    pub bytes_written: u64,
    pub ms: f64,
}

/// What a closed profile measured: the families that ran, in [`FAMILIES`] order.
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
    pub ns: u128,
}

/// The recorder's state while a profile is open.
pub(crate) struct Profiler {
    pub timing: ProfileTiming,
    pub counters: [Counters; FAMILIES.len()],
    /// Timestamps: the query sets, filled two queries per run, and each run's family.
    pub query_sets: Vec<wgpu::QuerySet>,
    pub run_families: Vec<u8>,
    /// The family of the run (timed pass or wall-clock group) now open.
    pub open: Option<u8>,
    /// Wall clock: when the open group started.
    pub group_start: Instant,
    /// The first error of a wait on the wall clock, reported when the profile closes.
    pub error: Option<String>,
}

impl Profiler {
    pub fn new(timing: ProfileTiming) -> Self {
        Self {
            timing,
            counters: [Counters::default(); FAMILIES.len()],
            query_sets: Vec::new(),
            run_families: Vec::new(),
            open: None,
            group_start: Instant::now(),
            error: None,
        }
    }

    /// The query set and indices of the next timed run, creating a set when the last is full.
    pub fn next_run(&mut self, device: &wgpu::Device, family: u8) -> (wgpu::QuerySet, u32, u32) {
        let run = self.run_families.len() as u32;
        let per_set = QUERIES_PER_SET / 2;
        if run.is_multiple_of(per_set) {
            self.query_sets.push(device.create_query_set(&wgpu::QuerySetDescriptor {
                label: Some("profile timestamps"),
                ty: wgpu::QueryType::Timestamp,
                count: QUERIES_PER_SET,
            }));
        }
        self.run_families.push(family);
        self.counters[family as usize].runs += 1;
        self.open = Some(family);
        let first = 2 * (run % per_set);
        (self.query_sets.last().expect("a set was just made").clone(), first, first + 1)
    }

    /// Closes the open wall-clock group, charging its time to its family.
    pub fn close_group(&mut self) {
        if let Some(f) = self.open.take() {
            let c = &mut self.counters[f as usize];
            c.ns += self.group_start.elapsed().as_nanos();
            c.runs += 1;
        }
        self.group_start = Instant::now();
    }

    /// The totals, with `ms_per_run` (timestamps, in run order) added to the run's families.
    pub fn finish(mut self, ms_per_run: &[f64]) -> KernelProfile {
        let mut ms = [0.0f64; FAMILIES.len()];
        for (&f, &t) in self.run_families.iter().zip(ms_per_run) {
            ms[f as usize] += t;
        }
        if self.timing == ProfileTiming::Wall {
            self.close_group();
            for (m, c) in ms.iter_mut().zip(&self.counters) {
                *m = c.ns as f64 * 1e-6;
            }
        }
        let families = FAMILIES
            .iter()
            .zip(&self.counters)
            .zip(ms)
            .filter(|((_, c), _)| c.dispatches > 0)
            .map(|((&family, c), ms)| FamilyProfile {
                family,
                dispatches: c.dispatches,
                runs: c.runs,
                bytes_read: c.bytes_read,
                bytes_written: c.bytes_written,
                ms,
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
        assert_eq!(conv("conv2d_backward_weight"), "conv2d-weight");
    }
}
