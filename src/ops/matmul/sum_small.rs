//! The batch-summing product for a small C (shaders/matmul_sum_small.wgsl): lanes along the
//! reduction instead of along C's columns, for a small ResNet's 1x1 weight gradients, whose few
//! channels leave most of the subgroup matmul's 16-32 x 64 tile as padding.
//!
//! Straight-line code per block shape, as in `subgroup.rs`: every accumulator a named register.

use super::{Problem, SUM_TARGET_GROUPS, software_max_k};
use crate::error::Result;
use crate::gpu::{ShaderSource, Template};
use crate::ops::shader;
use crate::tensor::Tensor;
use std::fmt::Write;
use std::sync::OnceLock;

/// The most cells of C one workgroup sums: its accumulators, one register of each lane apiece.
/// Past 64 a lane's accumulators and operands outgrow the CPU's vector registers: on lavapipe
/// (16 lanes, 128 images of 16x16) an 8x16 C as one block took 2.1-2.5 ms, as two 8x8 blocks
/// 1.0-1.7 ms, and one 8x8 block 0.6-0.8 ms.
const MAX_CELLS: u32 = 64;

/// The largest C this kernel takes (its sides rounded up to powers of two): past it the subgroup
/// matmul, whose broadcasts load each float of A once for a whole row of its tile, is as fast
/// despite its padding. See [`takes`].
const MAX_C_CELLS: usize = 128;

/// One generated program: the subgroup width and the block of C a workgroup sums.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct SumSmall {
    pub lanes: u32,
    pub rows: u32,
    pub cols: u32,
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    m: u32,
    n: u32,
    k4: u32,
    batch_a: u32,
    batch_b: u32,
    images: u32,
    batch: u32,
    lk: u32,
    alpha: f32,
    _pad: [u32; 3],
}

/// A block side for `len` rows or columns: 4, 8, 16 or 32, the smallest that holds them, at most
/// `max`.
fn side(len: usize, max: u32) -> u32 {
    (len.max(4).next_power_of_two() as u32).min(max)
}

impl SumSmall {
    /// The block for an `m` x `n` C: its shorter side whole (up to 16), the other as long as
    /// [`MAX_CELLS`] allows.
    pub fn for_problem(lanes: u32, m: usize, n: usize) -> Self {
        let (short, long) = if m <= n { (m, n) } else { (n, m) };
        let s = side(short, 16);
        let l = side(long, MAX_CELLS / s);
        let (rows, cols) = if m <= n { (s, l) } else { (l, s) };
        Self { lanes, rows, cols }
    }

    fn key(&self) -> String {
        format!("matmul_sum_small[l={} r={} c={}]", self.lanes, self.rows, self.cols)
    }

    /// The program: row offsets and accumulators, one step (the block's vec4s of B masked where
    /// the lane is past its run, then each row of A and its dot products), and the stores.
    pub fn source(&self) -> ShaderSource {
        let (rows, cols) = (self.rows, self.cols);
        let mut declare = String::new();
        for r in 0..rows {
            let _ = writeln!(declare, "    let ar{r} = min(row0 + {r}u, p.m - 1u) * p.k4;");
        }
        for c in 0..cols {
            let _ = writeln!(declare, "    let bc{c} = min(col0 + {c}u, p.n - 1u) * p.k4;");
        }
        for r in 0..rows {
            for c in 0..cols {
                let _ = writeln!(declare, "    var acc{r}_{c} = 0.0;");
            }
        }
        let mut step = String::new();
        for c in 0..cols {
            let _ = writeln!(step, "            let b{c} = select(vec4<f32>(0.0), b[bo + bc{c}], live);");
        }
        for r in 0..rows {
            let _ = writeln!(step, "            let a{r} = a[ao + ar{r}];");
            for c in 0..cols {
                let _ = writeln!(step, "            acc{r}_{c} = acc{r}_{c} + dot(a{r}, b{c});");
            }
        }
        let mut store = String::from("    let base = wg.z * p.m * p.n;\n");
        for r in 0..rows {
            for c in 0..cols {
                let _ = writeln!(store, "    let s{r}_{c} = subgroupAdd(acc{r}_{c});");
            }
        }
        store.push_str("    if (lane == 0u) {\n");
        for r in 0..rows {
            for c in 0..cols {
                let _ = writeln!(
                    store,
                    "        if (row0 + {r}u < p.m && col0 + {c}u < p.n) {{ c[base + (row0 + {r}u) * p.n + col0 + {c}u] = p.alpha * s{r}_{c}; }}"
                );
            }
        }
        store.push_str("    }\n");
        Template::new(shader("matmul_sum_small"), self.key())
            .set_u32("LANES", self.lanes)
            .set_u32("ROWS", rows)
            .set_u32("COLS", cols)
            .fill("DECLARE", declare)
            .fill("STEP", step)
            .fill("STORE", store)
            .build()
    }
}

/// Every block shape [`SumSmall::for_problem`] picks at `lanes` (for shader validation tests).
pub(crate) fn all_variants(lanes: u32) -> Vec<ShaderSource> {
    let mut seen = Vec::new();
    for m in [1, 5, 9, 17, 33] {
        for n in [1, 5, 9, 17, 33] {
            let v = SumSmall::for_problem(lanes, m, n);
            if !seen.contains(&v) {
                seen.push(v);
            }
        }
    }
    seen.iter().map(SumSmall::source).collect()
}

/// DECISIONNCE_MATMUL_SUM_SMALL=off: small sums run on the subgroup matmul's tiles, for comparison.
fn enabled() -> bool {
    static OFF: OnceLock<bool> = OnceLock::new();
    !crate::ops::switched_off(&OFF, "DECISIONNCE_MATMUL_SUM_SMALL")
}

/// Whether `pr` (an nt product summed over its batch) runs here: both operands contiguous along
/// K in whole vec4s, and a C of at most [`MAX_C_CELLS`] cells, its sides rounded up to powers of
/// two. On lavapipe at 16 lanes, 128 images of 16x16 as a 1x1 layer's weight gradient (min of 7,
/// alternated three times with DECISIONNCE_MATMUL_SUM_SMALL=off on a loud host): 8 x 8 0.6-0.9
/// against 2.4-2.9 ms, 16 x 4 0.8-1.0 against 2.6-2.7 ms, 8 x 16 1.0-1.7 against 2.4-2.9 ms; at
/// 8x8 maps 8 x 8 0.4-0.6 against 0.8-0.9 ms. Past it, as one block of 256 cells: 8 x 32
/// 2.4-3.2 against 2.5-3.0 ms, and as two of 16x16, 16 x 32 3.4-3.9 against 2.3-3.0 ms.
pub(crate) fn takes(pr: &Problem) -> bool {
    let whole_vec4s = pr.k.is_multiple_of(4) && pr.batch_a.is_multiple_of(4) && pr.batch_b.is_multiple_of(4);
    let cells = |len: usize| len.max(4).next_power_of_two();
    enabled()
        && !pr.opts.trans_a
        && pr.opts.trans_b
        && whole_vec4s
        && pr.batch_a > 0
        && pr.batch_b > 0
        && cells(pr.m) * cells(pr.n) <= MAX_C_CELLS
}

/// The loop iterations one lane of a workgroup runs over `images` images, which lavapipe's
/// loop limit counts: each image step's K steps and its own one.
fn iterations(images: usize, groups: usize, k_steps: usize) -> usize {
    images.div_ceil(groups) * (k_steps + 1)
}

/// Images each workgroup sums: enough runs that `blocks` blocks of C give the device about
/// [`SUM_TARGET_GROUPS`] workgroups, each run inside `limit` loop iterations where there is one
/// (a software adapter's); 0 when even one image is past it.
fn run_images(batch: usize, blocks: usize, groups: usize, k_steps: usize, limit: Option<usize>) -> usize {
    let mut images = batch.div_ceil(SUM_TARGET_GROUPS.div_ceil(blocks.max(1))).max(1);
    if let Some(limit) = limit {
        if iterations(1, groups, k_steps) > limit {
            return 0;
        }
        // Whole lane groups of images fit in `limit / (k_steps + 1)` image steps.
        images = images.min(groups * (limit / (k_steps + 1)));
    }
    images
}

/// C = alpha * sum over the batch of A[i] B[i]^T as [m, n], where [`takes`] says so, at `lanes`.
/// `None` where even one image per workgroup would run past the software adapter's loop limit
/// (the caller's path then decides).
pub(crate) fn sum(a: &Tensor, b: &Tensor, pr: Problem, alpha: f32, lanes: u32) -> Result<Option<Tensor>> {
    let gpu = a.gpu();
    let v = SumSmall::for_problem(lanes, pr.m, pr.n);
    let k4 = pr.k / 4;
    // Lanes along K: the smallest power of two that holds an image's vec4s (at most all of
    // them); the other lane groups take other images of the run.
    let lk = (k4.max(1).next_power_of_two() as u32).min(lanes);
    let groups = (lanes / lk) as usize;
    let k_steps = k4.div_ceil(lk as usize);
    let blocks = pr.m.div_ceil(v.rows as usize) * pr.n.div_ceil(v.cols as usize);
    // The same limit as the subgroup matmul's, in its units (4 k an iteration).
    let limit = gpu.is_software().then(|| software_max_k(super::MatmulKernel::Subgroup) / 4);
    let images = run_images(pr.batch, blocks, groups, k_steps, limit);
    if images == 0 {
        return Ok(None);
    }
    let runs = pr.batch.div_ceil(images);
    let params = Params {
        m: pr.m as u32,
        n: pr.n as u32,
        k4: k4 as u32,
        batch_a: (pr.batch_a / 4) as u32,
        batch_b: (pr.batch_b / 4) as u32,
        images: images as u32,
        batch: pr.batch as u32,
        lk,
        alpha,
        _pad: [0; 3],
    };
    let kernel = gpu.generated_kernel(&v.key(), "matmul_sum_small", || v.source())?;
    let partial = Tensor::empty(gpu, &[runs, pr.m, pr.n])?;
    let groups_xyz =
        [pr.n.div_ceil(v.cols as usize) as u32, pr.m.div_ceil(v.rows as usize) as u32, runs as u32];
    let flops = 2 * (pr.m * pr.n * pr.k * pr.batch) as u64;
    let shape = || format!("sum of {}: {}x{}x{} nt", pr.batch, pr.m, pr.n, pr.k);
    gpu.dispatch_shaped(
        &kernel,
        bytemuck::bytes_of(&params),
        &[a.bind(1), b.bind(2), partial.bind(3)],
        groups_xyz,
        flops,
        &shape,
    )?;
    Ok(Some(super::sum_of_runs(partial, pr.m, pr.n)?))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn blocks_hold_the_short_side_whole_within_the_registers() {
        let v = |m, n| {
            let s = SumSmall::for_problem(16, m, n);
            (s.rows, s.cols)
        };
        assert_eq!(v(8, 8), (8, 8));
        assert_eq!(v(8, 32), (8, 8));
        assert_eq!(v(32, 8), (8, 8));
        assert_eq!(v(16, 8), (8, 8));
        assert_eq!(v(4, 16), (4, 16));
        assert_eq!(v(16, 3), (16, 4));
        assert_eq!(v(1, 1), (4, 4));
        assert_eq!(v(5, 3), (8, 4));
        assert_eq!(v(3, 200), (4, 16));
        for m in 1..70 {
            for n in 1..70 {
                let s = SumSmall::for_problem(16, m, n);
                assert!(s.rows * s.cols <= MAX_CELLS, "{m}x{n}");
            }
        }
    }

    #[test]
    fn takes_small_sums_of_whole_vec4s_along_k() {
        if !enabled() {
            return; // DECISIONNCE_MATMUL_SUM_SMALL=off in this environment
        }
        let nt = super::super::MatmulOptions { trans_a: false, trans_b: true };
        let pr = |m, n, k, opts| Problem { m, n, k, batch: 128, batch_a: m * k, batch_b: n * k, opts };
        assert!(takes(&pr(8, 8, 256, nt)), "the tiny model's 8 x 8 layer");
        assert!(takes(&pr(8, 16, 64, nt)));
        assert!(takes(&pr(3, 5, 4, nt)));
        assert!(!takes(&pr(8, 32, 256, nt)), "the subgroup matmul's tiles are as fast");
        assert!(!takes(&pr(9, 9, 256, nt)), "16 x 16 once rounded");
        assert!(!takes(&pr(8, 8, 254, nt)), "K in whole vec4s");
        assert!(!takes(&pr(8, 8, 256, super::super::MatmulOptions::default())), "B contiguous along K");
        assert!(!takes(&Problem { batch_a: 0, ..pr(8, 8, 256, nt) }), "a shared A");
    }

    #[test]
    fn runs_fill_the_device_inside_the_software_loop_limit() {
        let max = software_max_k(super::super::MatmulKernel::Subgroup) / 4;
        let limit = Some(max);
        // (batch, blocks, lane groups, K steps an image)
        for (batch, blocks, groups, k_steps) in [
            (128, 1, 1, 4),
            (128, 2, 4, 1),
            (70_000, 1, 4, 1),
            (10_000_000, 1, 1, 1),
            (3, 4, 1, 50_000),
            (1, 1, 1, 1),
        ] {
            let images = run_images(batch, blocks, groups, k_steps, limit);
            assert!(images >= 1, "{batch} {blocks} {groups} {k_steps}");
            assert!(iterations(images, groups, k_steps) <= max, "{batch} {blocks} {groups} {k_steps}");
            let workgroups = blocks * batch.div_ceil(images);
            assert!(
                workgroups >= SUM_TARGET_GROUPS.min(blocks * batch) / 2,
                "{batch} {blocks}: {workgroups}"
            );
        }
        assert_eq!(run_images(128, 1, 1, 4, None), 4, "32 runs of 4 images");
        assert_eq!(run_images(1, 1, 1, 70_000, limit), 0, "one image past the limit");
        assert_eq!(run_images(10_000_000, 1, 1, 1, None), 312_500);
    }
}
