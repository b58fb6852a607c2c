//! Benchmarks of the CNN kernels (conv2d, batchnorm, average pooling) at RN50 shapes, shared by
//! `decisionnce bench` and `benches/`.

use super::{BenchConfig, BenchResult, measure};
use crate::error::Result;
use crate::gpu::Gpu;
use crate::ops::conv2d::{self, Conv2dGeometry};
use crate::ops::{Conv2dKernel, Conv2dOptions, MatmulKernel, MatmulOptions};
use crate::tensor::Tensor;

fn random_tensor(gpu: &Gpu, shape: &[usize], seed: u64) -> Result<Tensor> {
    use rand::{Rng, SeedableRng};
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let n: usize = shape.iter().product();
    let data: Vec<f32> = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
    Tensor::from_slice(gpu, &data, shape)
}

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
        format!(
            "{}x{}x{}x{} k{} s{} p{} -> {}",
            self.batch, self.cin, self.hw, self.hw, self.kernel, self.stride, self.pad, self.cout
        )
    }
}

/// Representative RN50 (CLIP ModifiedResNet) convolutions at 224x224: the stem, and the 1x1 and
/// 3x3 convolutions of each stage's bottleneck.
pub fn conv_suite(batch: usize) -> Vec<ConvShape> {
    let c = |cin, cout, hw, kernel, stride, pad| ConvShape { batch, cin, cout, hw, kernel, stride, pad };
    vec![
        c(3, 32, 224, 3, 2, 1),
        c(32, 32, 112, 3, 1, 1),
        c(64, 64, 56, 1, 1, 0),
        c(64, 64, 56, 3, 1, 1),
        c(128, 128, 28, 3, 1, 1),
        c(256, 256, 14, 3, 1, 1),
        c(256, 1024, 14, 1, 1, 0),
        c(512, 512, 7, 3, 1, 1),
    ]
}

/// Times conv2d forward, or backward (data and weight gradients together), on `kernel`
/// (the adapter's default when `None`).
pub fn conv2d(
    gpu: &Gpu,
    s: ConvShape,
    backward: bool,
    kernel: Option<Conv2dKernel>,
    cfg: BenchConfig,
) -> Result<BenchResult> {
    let kernel = kernel.unwrap_or_else(|| Conv2dKernel::for_gpu(gpu));
    let g = s.geometry()?;
    let x = random_tensor(gpu, &[g.batch, g.cin, g.h, g.w], 1)?;
    let w = random_tensor(gpu, &[g.cout, g.cin, g.kh, g.kw], 2)?;
    let flops = 2.0 * g.macs() as f64;
    if backward {
        let gy = random_tensor(gpu, &g.out_shape(), 3)?;
        let name = format!("conv2d-backward/{}", kernel.name());
        measure(gpu, &name, &s.label(), Some(2.0 * flops), None, cfg, || {
            conv2d::backward_data_raw(&gy, &w, &g, kernel)?;
            conv2d::backward_weight_raw(&gy, &x, &g, kernel).map(drop)
        })
    } else {
        let b = random_tensor(gpu, &[g.cout], 4)?;
        let name = format!("conv2d/{}", kernel.name());
        measure(gpu, &name, &s.label(), Some(flops), None, cfg, || {
            conv2d::forward_raw(&x, &w, Some(&b), &g, kernel).map(drop)
        })
    }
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
