//! The engine as a library, with no CLIP: a small MLP learns to tell two interleaved spirals
//! apart. The forward pass is a tensor program (matmul, add, tanh, sigmoid, log); `backward()`
//! records the gradient kernels; Adam updates the parameters on the device. Nothing is read back
//! to the host but the loss every 100 steps and the predictions at the end.
//!
//!     cargo run --release --example spirals

use decisionnce::nn::Module;
use decisionnce::train::{Adam, AdamConfig};
use decisionnce::{AdapterChoice, Gpu, Result, Tensor, no_grad};
use rand::{Rng, SeedableRng};

/// Two spirals of `n` points each, with a little noise: points [2n, 2] and labels [2n, 1].
fn spirals(n: usize, rng: &mut impl Rng) -> (Vec<f32>, Vec<f32>) {
    let (mut x, mut y) = (Vec::with_capacity(4 * n), Vec::with_capacity(2 * n));
    for class in 0..2 {
        for i in 0..n {
            let t = 0.25 + 2.5 * std::f32::consts::PI * i as f32 / n as f32;
            let sign = if class == 0 { 1.0 } else { -1.0 };
            let r = t / (2.5 * std::f32::consts::PI);
            x.push(sign * r * t.cos() + rng.random_range(-0.02..0.02));
            x.push(sign * r * t.sin() + rng.random_range(-0.02..0.02));
            y.push(class as f32);
        }
    }
    (x, y)
}

/// A linear layer's weight [fan_in, fan_out] (uniform, PyTorch's default range) and bias.
fn linear(gpu: &Gpu, fan_in: usize, fan_out: usize, rng: &mut impl Rng) -> Result<(Tensor, Tensor)> {
    let bound = 1.0 / (fan_in as f32).sqrt();
    let w: Vec<f32> = (0..fan_in * fan_out).map(|_| rng.random_range(-bound..bound)).collect();
    Ok((
        Tensor::parameter(gpu, &w, &[fan_in, fan_out])?,
        Tensor::parameter(gpu, &vec![0.0; fan_out], &[fan_out])?,
    ))
}

struct Mlp {
    layers: Vec<(Tensor, Tensor)>,
}

impl Mlp {
    /// Logits [N, 1] of points [N, 2].
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut h = x.clone();
        for (i, (w, b)) in self.layers.iter().enumerate() {
            h = h.matmul(w)?.add(b)?;
            if i + 1 < self.layers.len() {
                h = h.tanh()?;
            }
        }
        Ok(h)
    }
}

impl Module for Mlp {
    fn parameters(&self) -> Vec<(String, Tensor)> {
        let mut out = Vec::new();
        for (i, (w, b)) in self.layers.iter().enumerate() {
            out.push((format!("layer{i}.weight"), w.clone()));
            out.push((format!("layer{i}.bias"), b.clone()));
        }
        out
    }
}

/// Binary cross-entropy of sigmoid(logits) against labels in {0, 1}.
fn bce(logits: &Tensor, labels: &Tensor, ones: &Tensor) -> Result<Tensor> {
    let p = logits.sigmoid()?;
    let pos = labels.mul(&p.add_scalar(1e-7)?.log()?)?;
    let neg = ones.sub(labels)?.mul(&ones.sub(&p)?.add_scalar(1e-7)?.log()?)?;
    pos.add(&neg)?.mean_all()?.neg()
}

fn main() -> Result<()> {
    let gpu = Gpu::new(AdapterChoice::from_env()?)?;
    println!("adapter: {}", gpu.adapter_description());
    let mut rng = rand::rngs::StdRng::seed_from_u64(7);
    let n = 200;
    let (points, classes) = spirals(n, &mut rng);
    let x = Tensor::from_slice(&gpu, &points, &[2 * n, 2])?;
    let y = Tensor::from_slice(&gpu, &classes, &[2 * n, 1])?;
    let ones = Tensor::ones(&gpu, &[2 * n, 1])?;
    let mlp = Mlp {
        layers: vec![
            linear(&gpu, 2, 32, &mut rng)?,
            linear(&gpu, 32, 32, &mut rng)?,
            linear(&gpu, 32, 1, &mut rng)?,
        ],
    };
    let mut adam = Adam::new(mlp.parameters(), AdamConfig { weight_decay: 0.0, ..AdamConfig::default() })?;
    let steps = 600;
    for step in 0..=steps {
        let loss = bce(&mlp.forward(&x)?, &y, &ones)?;
        if step % 100 == 0 {
            println!("step {step:>4}  loss {:.4}", loss.item()?);
        }
        if step == steps {
            break;
        }
        adam.zero_grad();
        loss.backward()?;
        adam.step(0.02)?;
    }
    let logits = {
        let _ng = no_grad();
        mlp.forward(&x)?.to_vec()?
    };
    let correct = logits.iter().zip(&classes).filter(|&(&z, &c)| (z > 0.0) == (c > 0.5)).count();
    println!("accuracy {correct}/{} ({:.1}%)", 2 * n, 100.0 * correct as f32 / (2 * n) as f32);
    Ok(())
}
