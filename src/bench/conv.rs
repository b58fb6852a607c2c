//! Benchmarks of the CNN kernels (conv2d, batchnorm, average pooling) at RN50 shapes, shared by
//! `decisionnce bench` and `benches/`.

use super::{BenchConfig, BenchResult, measure, random_tensor};
use crate::dtype::Dtype;
use crate::error::{Error, Result};
use crate::gpu::Gpu;
use crate::ops::conv2d::{self, Conv2dGeometry};
use crate::ops::{Conv2dKernel, Conv2dOptions, MatmulKernel, MatmulOptions};
use crate::tensor::Tensor;

/// One convolution: square input and kernel.
#[derive(Clone, Copy, Debug)]
pub struct ConvShape {
    pub batch: usize,
    pub cin: usize,
    pub cout: usize,
    pub hw: usize,
    pub kernel: usize,
    pub stride: usize,
    pub pad: usize,
}

impl ConvShape {
    fn geometry(&self) -> Result<Conv2dGeometry> {
        Conv2dGeometry::new(
            &[self.batch, self.cin, self.hw, self.hw],
            &[self.cout, self.cin, self.kernel, self.kernel],
            None,
            Conv2dOptions::new(self.stride, self.pad),
        )
    }
    fn label(&self) -> String {
        let x = [self.batch, self.cin, self.hw, self.hw];
        conv2d::label(x, self.cout, self.kernel, self.kernel, self.stride, self.pad)
    }
}

/// Convolutions of `batch` images, each (cin, cout, hw, kernel, stride, pad).
fn suite(batch: usize, layers: &[(usize, usize, usize, usize, usize, usize)]) -> Vec<ConvShape> {
    let shape =
        |&(cin, cout, hw, kernel, stride, pad): &_| ConvShape { batch, cin, cout, hw, kernel, stride, pad };
    layers.iter().map(shape).collect()
}

/// Representative RN50 (CLIP ModifiedResNet) convolutions at 224x224: the stem, and the 1x1 and
/// 3x3 convolutions of each stage's bottleneck.
pub fn conv_suite(batch: usize) -> Vec<ConvShape> {
    let layers = [
        (3, 32, 224, 3, 2, 1),
        (32, 32, 112, 3, 1, 1),
        (64, 64, 56, 1, 1, 0),
        (64, 64, 56, 3, 1, 1),
        (128, 128, 28, 3, 1, 1),
        (256, 256, 14, 3, 1, 1),
        (256, 1024, 14, 1, 1, 0),
        (512, 512, 7, 3, 1, 1),
    ];
    suite(batch, &layers)
}

/// The tiny model's (`ClipConfig::tiny`, 64 px) convolutions whose gradients run on conv2d
/// kernels in a training step: the stem and bottleneck 3x3s, and the 1x1s (their weight
/// gradients; their forward and data gradient are GEMMs). `batch` is images (segments x frames).
pub fn tiny_conv_suite(batch: usize) -> Vec<ConvShape> {
    let layers = [
        (3, 4, 64, 3, 2, 1),
        (4, 4, 32, 3, 1, 1),
        (4, 8, 32, 3, 1, 1),
        (8, 8, 16, 3, 1, 1),
        (16, 16, 16, 3, 1, 1),
        (32, 32, 8, 3, 1, 1),
        (64, 64, 4, 3, 1, 1),
        (8, 32, 16, 1, 1, 0),
        (32, 16, 16, 1, 1, 0),
        (128, 256, 2, 1, 1, 0),
    ];
    suite(batch, &layers)
}

/// Times conv2d forward on `kernel` (the adapter's default when `None`) with `precision`
/// storage (f16: named `conv2d/KERNEL/f16`).
pub fn conv2d(
    gpu: &Gpu,
    s: ConvShape,
    kernel: Option<Conv2dKernel>,
    precision: Dtype,
    cfg: BenchConfig,
) -> Result<BenchResult> {
    let kernel = kernel.unwrap_or_else(|| Conv2dKernel::for_gpu(gpu));
    let g = s.geometry()?;
    let x = random_tensor(gpu, &[g.batch, g.cin, g.h, g.w], 1)?.to_dtype(precision)?;
    let w = random_tensor(gpu, &[g.cout, g.cin, g.kh, g.kw], 2)?.to_dtype(precision)?;
    // No bias: CLIP's convolutions have none, and the GEMM it is compared with neither.
    let name = super::with_precision(format!("conv2d/{}", kernel.name()), precision);
    measure(gpu, &name, &s.label(), Some(2.0 * g.macs() as f64), None, cfg, || {
        conv2d::forward_raw(&x, &w, None, &g, kernel).map(drop)
    })
}

/// The forward of conv2d plain and with the output's per-channel moments summed in its
/// stores (what a train-mode BatchNorm that follows takes), `rounds` alternations, the best
/// median of each. The moments run's name says whether the launch could sum them.
pub fn conv2d_vs_moments(
    gpu: &Gpu,
    s: ConvShape,
    kernel: Option<Conv2dKernel>,
    precision: Dtype,
    rounds: usize,
    cfg: BenchConfig,
) -> Result<(BenchResult, BenchResult)> {
    let kernel = kernel.unwrap_or_else(|| Conv2dKernel::for_gpu(gpu));
    let g = s.geometry()?;
    let x = random_tensor(gpu, &[g.batch, g.cin, g.h, g.w], 1)?.to_dtype(precision)?;
    let w = random_tensor(gpu, &[g.cout, g.cin, g.kh, g.kw], 2)?.to_dtype(precision)?;
    let summed = conv2d::forward_moments_raw(&x, &w, &g, kernel)?.1.is_some();
    let suffix = if summed { "+moments" } else { "+moments (not summed here)" };
    let name = super::with_precision(format!("conv2d{suffix}/{}", kernel.name()), precision);
    let flops = Some(2.0 * g.macs() as f64);
    let summing = || {
        measure(gpu, &name, &s.label(), flops, None, cfg, || {
            conv2d::forward_moments_raw(&x, &w, &g, kernel).map(drop)
        })
    };
    let (mut plain, mut measured) = (conv2d(gpu, s, Some(kernel), precision, cfg)?, summing()?);
    for _ in 1..rounds.max(1) {
        plain = faster(plain, conv2d(gpu, s, Some(kernel), precision, cfg)?);
        measured = faster(measured, summing()?);
    }
    Ok((plain, measured))
}

/// The result with the lower median.
fn faster(a: BenchResult, b: BenchResult) -> BenchResult {
    if b.median_ms < a.median_ms { b } else { a }
}

/// Times the data gradient and the weight gradient of conv2d, each alone (each does as many
/// multiply-adds as the forward), with `precision` storage.
pub fn conv2d_backward(
    gpu: &Gpu,
    s: ConvShape,
    kernel: Option<Conv2dKernel>,
    precision: Dtype,
    cfg: BenchConfig,
) -> Result<[BenchResult; 2]> {
    let kernel = kernel.unwrap_or_else(|| Conv2dKernel::for_gpu(gpu));
    let g = s.geometry()?;
    let x = random_tensor(gpu, &[g.batch, g.cin, g.h, g.w], 1)?.to_dtype(precision)?;
    let w = random_tensor(gpu, &[g.cout, g.cin, g.kh, g.kw], 2)?.to_dtype(precision)?;
    let gy = random_tensor(gpu, &g.out_shape(), 3)?.to_dtype(precision)?;
    let flops = Some(2.0 * g.macs() as f64);
    let name = |pass: &str| super::with_precision(format!("{pass}/{}", kernel.name()), precision);
    let data = measure(gpu, &name("conv2d-data"), &s.label(), flops, None, cfg, || {
        conv2d::backward_data_raw(&gy, &w, &g, kernel).map(drop)
    })?;
    let weight = measure(gpu, &name("conv2d-weight"), &s.label(), flops, None, cfg, || {
        conv2d::backward_weight_raw(&gy, &x, &g, kernel).map(drop)
    })?;
    Ok([data, weight])
}

/// The GEMM of the same size as the convolution's forward pass: [Cout, Cin*KH*KW] times
/// [Cin*KH*KW, N*OH*OW], on the adapter's default matmul kernel.
pub fn conv_equivalent_gemm(gpu: &Gpu, s: ConvShape, cfg: BenchConfig) -> Result<BenchResult> {
    let g = s.geometry()?;
    let (m, n, k) = (g.cout, g.batch * g.oh * g.ow, g.cin * g.kh * g.kw);
    let kernel = MatmulKernel::for_gpu(gpu);
    let a = random_tensor(gpu, &[m, k], 1)?;
    let b = random_tensor(gpu, &[k, n], 2)?;
    let label = format!("{m}x{n}x{k} nn (as {})", s.label());
    measure(
        gpu,
        &format!("matmul/{}", kernel.name()),
        &label,
        Some(2.0 * (m * n * k) as f64),
        None,
        cfg,
        || a.matmul_with(&b, MatmulOptions::default(), kernel).map(drop),
    )
}

/// Conv2d forward and its equal GEMM, measured alternately `rounds` times (the machine may be
/// shared: alternating exposes both to the same load); the best median of each is kept.
pub fn conv_vs_gemm(
    gpu: &Gpu,
    s: ConvShape,
    kernel: Option<Conv2dKernel>,
    rounds: usize,
    cfg: BenchConfig,
) -> Result<(BenchResult, BenchResult)> {
    let mut conv = conv2d(gpu, s, kernel, Dtype::F32, cfg)?;
    let mut gemm = conv_equivalent_gemm(gpu, s, cfg)?;
    for _ in 1..rounds.max(1) {
        conv = faster(conv, conv2d(gpu, s, kernel, Dtype::F32, cfg)?);
        gemm = faster(gemm, conv_equivalent_gemm(gpu, s, cfg)?);
    }
    Ok((conv, gemm))
}

/// One batchnorm or pooling input: [batch, channels, hw, hw].
#[derive(Clone, Copy, Debug)]
pub struct MapShape {
    pub batch: usize,
    pub channels: usize,
    pub hw: usize,
}

impl MapShape {
    fn dims(&self) -> [usize; 4] {
        [self.batch, self.channels, self.hw, self.hw]
    }
    fn numel(&self) -> usize {
        self.batch * self.channels * self.hw * self.hw
    }
    fn label(&self) -> String {
        crate::tensor::shape_label(&self.dims())
    }
}

/// RN50's batchnorm inputs: the stem, and each stage's widest activation.
pub fn batchnorm_suite(batch: usize) -> Vec<MapShape> {
    [(32, 112), (64, 56), (256, 56), (512, 28), (1024, 14), (2048, 7)]
        .into_iter()
        .map(|(channels, hw)| MapShape { batch, channels, hw })
        .collect()
}

/// RN50's AvgPool2d(2) inputs: after the stem, in the stride-2 bottlenecks and their
/// downsample branches. (shape, kernel)
pub fn avgpool_suite(batch: usize) -> Vec<(MapShape, usize)> {
    [(64, 112), (128, 56), (256, 56), (256, 28), (512, 28), (512, 14), (1024, 14)]
        .into_iter()
        .map(|(channels, hw)| (MapShape { batch, channels, hw }, 2))
        .collect()
}

/// Which of batchnorm's fused train-mode chains `bench batchnorm --fused` times.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum NormFusion {
    /// avg_pool2d(relu(bn(x)), 2): a stem's last norm, a stride-2 block's middle one.
    ReluPool,
    /// relu(bn(x) + bn2(x2)): a block's last norm and its downsample branch's.
    Pair,
}

impl NormFusion {
    pub const NAMES: [(&'static str, NormFusion); 2] =
        [("relu-pool", NormFusion::ReluPool), ("pair", NormFusion::Pair)];

    pub fn parse(s: &str) -> Result<Self> {
        let wanted = s.trim().to_ascii_lowercase();
        Self::NAMES.iter().find(|(n, _)| *n == wanted).map(|&(_, f)| f).ok_or_else(|| {
            Error::invalid(
                "bench batchnorm",
                format!("unknown --fused chain '{wanted}': expected relu-pool or pair"),
            )
        })
    }
    pub fn name(self) -> &'static str {
        Self::NAMES.iter().find(|(_, f)| *f == self).map_or("?", |(n, _)| n)
    }
}

/// Times one of batchnorm's fused chains in train mode, forward or backward, with GB/s over
/// the bytes its passes stream (each pass's reads and writes of activations).
fn fused_batchnorm(
    gpu: &Gpu,
    s: MapShape,
    fusion: NormFusion,
    backward: bool,
    kernel: crate::ops::BatchNormKernel,
    precision: Dtype,
    cfg: BenchConfig,
) -> Result<BenchResult> {
    use crate::ops::NormParams;
    use crate::ops::batchnorm::{
        pair_backward_raw, pair_forward_raw, relu_pool_backward_raw, relu_pool_forward_raw,
    };
    let c = s.channels;
    let x = random_tensor(gpu, &s.dims(), 1)?.to_dtype(precision)?;
    let (w, b) = (random_tensor(gpu, &[c], 2)?, random_tensor(gpu, &[c], 3)?);
    let running = [
        (Tensor::zeros(gpu, &[c])?, Tensor::ones(gpu, &[c])?),
        (Tensor::zeros(gpu, &[c])?, Tensor::ones(gpu, &[c])?),
    ];
    let norm = |i: usize| NormParams {
        weight: &w,
        bias: &b,
        running: Some((&running[i].0, &running[i].1)),
        moments: None,
    };
    let opts = crate::ops::BatchNormOptions::default();
    let pass = if backward { "batchnorm-backward" } else { "batchnorm" };
    let name = super::with_precision(format!("{pass}/train/{}/{}", kernel.name(), fusion.name()), precision);
    let bytes = (precision.size() * s.numel()) as f64;
    match fusion {
        NormFusion::ReluPool => {
            if backward {
                let (y, stats) = relu_pool_forward_raw(&x, &norm(0), &opts, kernel)?;
                let gp = random_tensor(gpu, y.shape(), 4)?.to_dtype(precision)?;
                // Two passes reading x and the quarter-size gradient, the second writing dx.
                measure(gpu, &name, &s.label(), None, Some(3.5 * bytes), cfg, || {
                    relu_pool_backward_raw(&x, &gp, &w, &stats, &opts, kernel).map(drop)
                })
            } else {
                // x read twice, the pooled quarter written.
                measure(gpu, &name, &s.label(), None, Some(2.25 * bytes), cfg, || {
                    relu_pool_forward_raw(&x, &norm(0), &opts, kernel).map(drop)
                })
            }
        }
        NormFusion::Pair => {
            let x2 = random_tensor(gpu, &s.dims(), 5)?.to_dtype(precision)?;
            if backward {
                let (_, stats) = pair_forward_raw(&x, &norm(0), &x2, &norm(1), &opts, kernel)?;
                let gy = random_tensor(gpu, &s.dims(), 4)?.to_dtype(precision)?;
                // Two passes reading x, x2 and dy, the second writing dx and dx2.
                measure(gpu, &name, &s.label(), None, Some(8.0 * bytes), cfg, || {
                    pair_backward_raw(&x, &x2, &gy, &stats, &opts, kernel).map(drop)
                })
            } else {
                // x and x2 read twice, y written.
                measure(gpu, &name, &s.label(), None, Some(5.0 * bytes), cfg, || {
                    pair_forward_raw(&x, &norm(0), &x2, &norm(1), &opts, kernel).map(drop)
                })
            }
        }
    }
}

/// Times batchnorm forward (train mode with running statistics, or eval mode) or backward (all
/// three gradients). GB/s counts the tensor traffic of the kernels: train forward reads x twice
/// and writes y, eval reads once; backward reads x and dy twice (statistics, then dx; eval mode
/// without the batch statistics still sums for dweight) and writes dx.
/// With `fusion`, one of the fused train-mode chains instead ([`NormFusion`]).
#[allow(clippy::too_many_arguments)] // the benchmark's own knobs
pub fn batchnorm(
    gpu: &Gpu,
    s: MapShape,
    training: bool,
    backward: bool,
    kernel: Option<crate::ops::BatchNormKernel>,
    fusion: Option<NormFusion>,
    precision: Dtype,
    cfg: BenchConfig,
) -> Result<BenchResult> {
    use crate::ops::batchnorm::{backward_raw, forward_raw};
    let kernel = kernel.unwrap_or_else(|| crate::ops::BatchNormKernel::for_gpu(gpu));
    if let Some(fusion) = fusion {
        if !training {
            return Err(Error::invalid("bench batchnorm", "--fused times train-mode passes: drop --eval"));
        }
        return fused_batchnorm(gpu, s, fusion, backward, kernel, precision, cfg);
    }
    let c = s.channels;
    // Activations in `precision`; weight, bias and statistics stay f32, as in the model.
    let x = random_tensor(gpu, &s.dims(), 1)?.to_dtype(precision)?;
    let w = random_tensor(gpu, &[c], 2)?;
    let b = random_tensor(gpu, &[c], 3)?;
    let rm = Tensor::zeros(gpu, &[c])?;
    let rv = Tensor::ones(gpu, &[c])?;
    let opts = crate::ops::BatchNormOptions { training, ..Default::default() };
    let mode = super::with_precision(
        format!("{}/{}", if training { "train" } else { "eval" }, kernel.name()),
        precision,
    );
    let bytes = (precision.size() * s.numel()) as f64;
    if backward {
        let gy = random_tensor(gpu, &s.dims(), 4)?.to_dtype(precision)?;
        let (_, stats) = forward_raw(&x, &w, &b, Some((&rm, &rv)), &opts, kernel, None, false, None)?;
        let name = format!("batchnorm-backward/{mode}");
        measure(gpu, &name, &s.label(), None, Some(5.0 * bytes), cfg, || {
            backward_raw(&x, &gy, &w, &stats, &opts, kernel, Default::default(), None, true, true, true)
                .map(drop)
        })
    } else {
        let traffic = if training { 3.0 } else { 2.0 };
        measure(gpu, &format!("batchnorm/{mode}"), &s.label(), None, Some(traffic * bytes), cfg, || {
            forward_raw(&x, &w, &b, Some((&rm, &rv)), &opts, kernel, None, false, None).map(drop)
        })
    }
}

/// Times average pooling with kernel = stride = `k`, forward or backward (GB/s of input plus
/// output traffic).
pub fn avgpool(
    gpu: &Gpu,
    s: MapShape,
    k: usize,
    backward: bool,
    precision: Dtype,
    cfg: BenchConfig,
) -> Result<BenchResult> {
    let x = random_tensor(gpu, &s.dims(), 1)?.to_dtype(precision)?;
    let out = s.batch * s.channels * (s.hw / k) * (s.hw / k);
    let bytes = (precision.size() * (s.numel() + out)) as f64;
    let label = format!("{} k{k}", s.label());
    let name = |pass: &str| super::with_precision(pass.to_string(), precision);
    if backward {
        let gy = random_tensor(gpu, &[s.batch, s.channels, s.hw / k, s.hw / k], 2)?.to_dtype(precision)?;
        measure(gpu, &name("avgpool-backward"), &label, None, Some(bytes), cfg, || {
            crate::ops::pool::avg_pool2d_backward(&gy, s.dims(), k).map(drop)
        })
    } else {
        measure(gpu, &name("avgpool"), &label, None, Some(bytes), cfg, || x.avg_pool2d(k).map(drop))
    }
}
