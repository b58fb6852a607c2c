//! Spatial pooling over [N, C, H, W]: average pooling with kernel = stride (CLIP's
//! anti-aliased downsampling, AvgPool2d(k)), and the mean over the whole spatial grid (the
//! attention pool's mean token). Kernels: shaders/pool.wgsl; the spatial mean is a reduction.
//! Every op keeps its input's storage (f32 or f16; f16 arithmetic is f32).

use super::cast::cast_raw;
use super::reduce::sum_axis_raw;
use crate::dtype::Dtype;
use crate::error::{Error, Result};
use crate::gpu::{ShaderSource, grid_1d};
use crate::tensor::Tensor;

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    planes: u32,
    h: u32,
    w: u32,
    oh: u32,
    ow: u32,
    k: u32,
    gy: u32,
    scale: f32,
    row_log2: u32,
    _pad: [u32; 3],
}

/// A grid of `x_groups` by `rows` workgroups with the rows spread over y and z so that neither
/// exceeds 65535; kernels read row = wg.y + wg.z * gy. Returns the grid and gy.
pub(crate) fn rows_grid(x_groups: usize, rows: usize) -> ([u32; 3], u32) {
    let gy = rows.clamp(1, 65535);
    ([x_groups as u32, gy as u32, rows.div_ceil(gy) as u32], gy as u32)
}

/// Entry `entry` of shader `file` (pool or pool_tokens) storing its activations as `dtype`.
/// Every generated pooling program (for shader validation tests).
pub fn all_variants() -> Vec<ShaderSource> {
    ["pool", "pool_tokens"].into_iter().map(super::f16_program).collect()
}

fn split4(op: &'static str, shape: &[usize]) -> Result<[usize; 4]> {
    <[usize; 4]>::try_from(shape)
        .map_err(|_| Error::shape(op, format!("input must be [N, C, H, W], got {shape:?}")))
}

/// Whether a pool runs on pairs of windows (`avgpool2_*` in shaders/pool.wgsl): 2x2 windows
/// over rows of a multiple of 4, so that each row's vec4s and each output row's vec2s stay
/// inside it.
fn pairs(w: usize, k: usize) -> bool {
    k == 2 && w.is_multiple_of(4)
}

/// Threads per workgroup of the pooling kernels (the `@workgroup_size(64)` and the `64u` of
/// shaders/pool.wgsl's `spot`).
const POOL_WG: usize = 64;

/// Runs `entry` (avgpool_forward or avgpool_backward) on src, writing dst: the pair kernels
/// where [`pairs`] allows. Each output row gets the power of two of lanes that holds its windows
/// (at most a workgroup; wider rows continue on x), and a workgroup takes as many rows as fit:
/// one lane per thread's worth of work even on 2x2 maps. Measured on lavapipe, 128 images: a 2x2
/// pool of 4x4 maps ran at 0.2-0.4 GB/s with a workgroup per plane.
fn launch(entry: &'static str, src: &Tensor, dst: &Tensor, x: [usize; 4], k: usize) -> Result<()> {
    let [n, c, h, w] = x;
    let (oh, ow) = (h / k, w / k);
    let paired = pairs(w, k);
    let per_row = if paired { ow / 2 } else { ow };
    let row_lanes = per_row.next_power_of_two().min(POOL_WG);
    let row_groups = (n * c * oh).div_ceil(POOL_WG / row_lanes);
    let (groups, gy) = rows_grid(per_row.div_ceil(row_lanes), row_groups);
    let p = Params {
        planes: (n * c) as u32,
        h: h as u32,
        w: w as u32,
        oh: oh as u32,
        ow: ow as u32,
        k: k as u32,
        gy,
        scale: 1.0 / (k * k) as f32,
        row_log2: row_lanes.trailing_zeros(),
        _pad: [0; 3],
    };
    let gpu = src.gpu();
    let (entry, slots) = match (paired, entry) {
        (false, _) => (entry, [1, 2]),
        (true, "avgpool_forward") => ("avgpool2_forward", [3, 4]),
        (true, _) => ("avgpool2_backward", [5, 6]),
    };
    let kernel = super::storage_kernel(gpu, "pool", entry, src.dtype(), "avg_pool2d")?;
    let shape = || {
        format!("{} -> {}", crate::tensor::shape_label(src.shape()), crate::tensor::shape_label(dst.shape()))
    };
    gpu.dispatch_shaped(
        &kernel,
        bytemuck::bytes_of(&p),
        &[src.bind(slots[0]), dst.bind(slots[1])],
        groups,
        0,
        &shape,
    )
}

/// dX of average pooling: each window's k*k inputs get dY / k^2, the dropped edge zero.
pub(crate) fn avg_pool2d_backward(gy: &Tensor, x: [usize; 4], k: usize) -> Result<Tensor> {
    let dx = Tensor::empty_dtype(gy.gpu(), &x, gy.dtype())?;
    if !x[2].is_multiple_of(k) || !x[3].is_multiple_of(k) {
        dx.fill_(0.0)?;
    }
    launch("avgpool_backward", gy, &dx, x, k)?;
    Ok(dx)
}

impl Tensor {
    /// Average pooling of this [N, C, H, W] tensor over k x k windows with stride k, as
    /// PyTorch's `AvgPool2d(k)`: the output is [N, C, H / k, W / k] (floor), rows and columns
    /// past the last whole window are dropped.
    pub fn avg_pool2d(&self, k: usize) -> Result<Tensor> {
        let x = split4("avg_pool2d", self.shape())?;
        if k == 0 || x[2] < k || x[3] < k {
            return Err(Error::invalid(
                "avg_pool2d",
                format!("kernel {k} must be at least 1 and fit the {}x{} input", x[2], x[3]),
            ));
        }
        if self.numel() > u32::MAX as usize / 2 {
            return Err(Error::invalid("avg_pool2d", format!("input {:?} is too large", self.shape())));
        }
        let out = Tensor::empty_dtype(self.gpu(), &[x[0], x[1], x[2] / k, x[3] / k], self.dtype())?;
        if out.numel() > 0 {
            launch("avgpool_forward", self, &out, x, k)?;
        }
        Ok(out.record(
            "avg_pool2d",
            &[self],
            Box::new(move |g, _| Ok(vec![Some(avg_pool2d_backward(g, x, k)?)])),
        ))
    }

    /// Mean over the spatial grid: [N, C, H, W] -> [N, C] (adaptive average pooling to 1x1,
    /// flattened).
    pub fn spatial_mean(&self) -> Result<Tensor> {
        let [n, c, h, w] = split4("spatial_mean", self.shape())?;
        self.reshape(&[n, c, h * w])?.mean(2, false)
    }
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct TokenParams {
    planes: u32,
    c: u32,
    hw: u32,
    row: u32,
    inv_hw: f32,
    _pad: [u32; 3],
}

impl Tensor {
    /// The attention pool's tokens: this [N, C, H, W] map as [N, 1 + H*W, C], token 0 the
    /// spatial mean and token 1 + i position i, plus `pos` [1 + H*W, C] (CLIP's AttentionPool2d
    /// up to its projections). One pass each way where fusion is on; otherwise the composition
    /// (permute, mean, cat, add), which stays its reference.
    ///
    /// The tokens are stored as this map is (f32 or f16). `pos` is a parameter kept in f32 and
    /// read as such: an f16 `pos` is widened first (its gradient cast back).
    pub fn pool_tokens(&self, pos: &Tensor) -> Result<Tensor> {
        let op = "pool_tokens";
        let [n, c, h, w] = split4(op, self.shape())?;
        let (hw, l) = (h * w, h * w + 1);
        if pos.shape() != [l, c] {
            return Err(Error::shape(
                op,
                format!("a {h}x{w} map of {c} channels needs positions [{l}, {c}], got {:?}", pos.shape()),
            ));
        }
        if self.numel() > u32::MAX as usize / 2 || n * l * c > u32::MAX as usize / 2 {
            return Err(Error::invalid(op, format!("input {:?} is too large", self.shape())));
        }
        if !super::fusion::enabled() {
            let tokens = self.reshape(&[n, c, hw])?.permute(&[0, 2, 1])?;
            let mean = self.spatial_mean()?.reshape(&[n, 1, c])?;
            return Tensor::cat(&[&mean, &tokens], 1)?.add(&pos.to_dtype(self.dtype())?);
        }
        let pos = &pos.to_dtype(Dtype::F32)?;
        let dtype = self.dtype();
        let gpu = self.gpu();
        // Workgroups of 64 (shaders/pool_tokens.wgsl): maps are small where the pool runs.
        let groups = grid_1d(n * c, 64);
        let p = TokenParams {
            planes: (n * c) as u32,
            c: c as u32,
            hw: hw as u32,
            row: groups[0] * 64,
            inv_hw: 1.0 / hw.max(1) as f32,
            _pad: [0; 3],
        };
        let kernel = super::storage_kernel(gpu, "pool_tokens", "tokens_forward", dtype, op)?;
        let seq = Tensor::empty_dtype(gpu, &[n, l, c], dtype)?;
        gpu.dispatch(&kernel, bytemuck::bytes_of(&p), &[self.bind(1), pos.bind(2), seq.bind(3)], groups)?;
        let shape = [n, c, h, w];
        Ok(seq.record(
            op,
            &[self, pos],
            Box::new(move |g, needs| {
                let gpu = g.gpu();
                let dx = if needs[0] {
                    let dx = Tensor::empty_dtype(gpu, &shape, dtype)?;
                    let kernel =
                        super::storage_kernel(gpu, "pool_tokens", "tokens_backward", dtype, "pool_tokens")?;
                    gpu.dispatch(&kernel, bytemuck::bytes_of(&p), &[g.bind(4), dx.bind(5)], groups)?;
                    Some(dx)
                } else {
                    None
                };
                // pos is f32: its gradient sums the tokens' gradient in f32 and stays so.
                let dpos = needs[1]
                    .then(|| sum_axis_raw(&cast_raw(g, Dtype::F32)?, 1, n, l * c, 1.0)?.reshape(&[l, c]))
                    .transpose()?;
                Ok(vec![dx, dpos])
            }),
        ))
    }
}

/// Plain-CPU references for x as [N, C, H, W] (f64 accumulation).
pub mod cpu {
    pub fn avg_pool2d(x: &[f32], [n, c, h, w]: [usize; 4], k: usize) -> Vec<f32> {
        let (oh, ow) = (h / k, w / k);
        let mut out = vec![0.0; n * c * oh * ow];
        for plane in 0..n * c {
            for oy in 0..oh {
                for ox in 0..ow {
                    let mut s = 0.0f64;
                    for a in 0..k {
                        for b in 0..k {
                            s += x[(plane * h + oy * k + a) * w + ox * k + b] as f64;
                        }
                    }
                    out[(plane * oh + oy) * ow + ox] = (s / (k * k) as f64) as f32;
                }
            }
        }
        out
    }

    pub fn avg_pool2d_backward(gy: &[f32], [n, c, h, w]: [usize; 4], k: usize) -> Vec<f32> {
        let (oh, ow) = (h / k, w / k);
        let mut dx = vec![0.0; n * c * h * w];
        for plane in 0..n * c {
            for iy in 0..oh * k {
                for ix in 0..ow * k {
                    dx[(plane * h + iy) * w + ix] = gy[(plane * oh + iy / k) * ow + ix / k] / (k * k) as f32;
                }
            }
        }
        dx
    }

    /// The attention pool's tokens [N, 1 + H*W, C] (see `Tensor::pool_tokens`).
    pub fn pool_tokens(x: &[f32], pos: &[f32], [n, c, h, w]: [usize; 4]) -> Vec<f32> {
        let (hw, l) = (h * w, h * w + 1);
        let mean = spatial_mean(x, [n, c, h, w]);
        let mut out = vec![0.0; n * l * c];
        for b in 0..n {
            for ch in 0..c {
                out[b * l * c + ch] = mean[b * c + ch] + pos[ch];
                for i in 0..hw {
                    out[(b * l + 1 + i) * c + ch] = x[(b * c + ch) * hw + i] + pos[(1 + i) * c + ch];
                }
            }
        }
        out
    }

    pub fn spatial_mean(x: &[f32], [n, c, h, w]: [usize; 4]) -> Vec<f32> {
        let hw = h * w;
        (0..n * c)
            .map(|p| (x[p * hw..(p + 1) * hw].iter().map(|&v| v as f64).sum::<f64>() / hw as f64) as f32)
            .collect()
    }
}
