//! CLIP encoders against PyTorch (tests/fixtures/clip_model/, scripts/make_clip_model_fixtures.py).
//!
//! Tolerance: |got - want| <= atol + rtol |want| with rtol = 1e-3 and atol = 10x PyTorch's own
//! float32 error on that output (max |f32 - f64| over the tensor, recorded by the script), so
//! the engine may differ from the float64 truth by ten times what PyTorch's float32 does.

use crate::common::{assert_close, gpu};
use decisionnce::clip::{ModifiedResNet, VisionConfig};
use decisionnce::io::TensorFile;
use decisionnce::nn::{Module, Weights};
use decisionnce::{Error, Result, Tensor};
use std::collections::HashMap;

const DIR: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/clip_model");
const RTOL: f32 = 1e-3;

struct FileWeights(TensorFile);

impl Weights for FileWeights {
    fn parameter(&mut self, name: &str, shape: &[usize]) -> Result<Tensor> {
        Ok(self.buffer(name, shape)?.requires_grad_())
    }
    fn buffer(&mut self, name: &str, shape: &[usize]) -> Result<Tensor> {
        let (data, s) = self.0.f32(name)?;
        if s != shape {
            return Err(Error::Shape { op: "load", detail: format!("{name}: {s:?} vs {shape:?}") });
        }
        Tensor::from_slice(&gpu(), &data, &s)
    }
}

struct Expected {
    file: TensorFile,
    errors: HashMap<String, f64>,
}

impl Expected {
    fn open() -> Self {
        let file = TensorFile::open(format!("{DIR}/expected.safetensors")).unwrap();
        let errors = serde_json::from_str(&file.metadata("f32_error").unwrap()).unwrap();
        Self { file, errors }
    }
    fn get(&self, name: &str) -> Vec<f32> {
        self.file.f32(name).unwrap().0
    }
    fn check(&self, name: &str, got: &Tensor) {
        let (want, shape) = self.file.f32(name).unwrap();
        assert_eq!(got.shape(), shape.as_slice(), "{name}: shape");
        let atol = 10.0 * self.errors[name] as f32;
        assert_close(name, &got.to_vec().unwrap(), &want, atol, RTOL);
    }
}

fn tiny_vision() -> VisionConfig {
    VisionConfig { layers: [2, 1, 1, 1], width: 4, heads: 2, image_resolution: 64, output_dim: 32 }
}

#[test]
fn vision_matches_pytorch_in_eval_and_train_mode() {
    let g = gpu();
    let exp = Expected::open();
    let mut w = FileWeights(TensorFile::open(format!("{DIR}/tiny.safetensors")).unwrap());
    let mut visual = ModifiedResNet::load(&mut w, "visual", &tiny_vision()).unwrap();
    let pixels = Tensor::from_slice(&g, &exp.get("pixels"), &[2, 3, 64, 64]).unwrap();
    {
        let _ng = decisionnce::no_grad();
        exp.check("image_eval", &visual.forward(&pixels).unwrap());
    }
    visual.set_train(true);
    let out = visual.forward(&pixels).unwrap();
    exp.check("image_train", &out);
    let wi = Tensor::from_slice(&g, &exp.get("w_image"), &[2, 32]).unwrap();
    out.mul(&wi).unwrap().sum_all().unwrap().backward().unwrap();
    let params: HashMap<String, Tensor> = visual.parameters().into_iter().collect();
    for name in exp.file.names().iter().filter_map(|n| n.strip_prefix("grad.visual.")) {
        let p = &params[&format!("visual.{name}")];
        exp.check(&format!("grad.visual.{name}"), &p.grad().unwrap());
    }
    let buffers: HashMap<String, Tensor> = visual.buffers().into_iter().collect();
    for name in exp.file.names().iter().filter_map(|n| n.strip_prefix("after.")) {
        exp.check(&format!("after.{name}"), &buffers[name]);
    }
}
