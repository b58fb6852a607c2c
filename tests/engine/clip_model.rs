//! CLIP encoders against PyTorch (tests/fixtures/clip_model/, scripts/make_clip_model_fixtures.py):
//! a tiny random CLIP (ModifiedResNet width 4, layers 2-1-1-1, 64 px; text width 64, 2 layers,
//! vocabulary 256) loaded from safetensors, .pth and DecisionNCE's nested .pth.
//!
//! Tolerance: |got - want| <= atol + rtol |want| with rtol = 1e-3 and atol = 10x PyTorch's own
//! float32 error on that output (max |f32 - f64| over the tensor, which the script records; the
//! reference values are PyTorch's float64 results). On lavapipe the engine's worst element is
//! within 0.8-4.5x PyTorch's float32 error.

use crate::common::{assert_close, gpu};
use decisionnce::clip::{ClipModel, HostTensor, StateDict};
use decisionnce::io::TensorFile;
use decisionnce::nn::Module;
use decisionnce::{Tensor, no_grad};
use std::collections::HashMap;

const DIR: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/clip_model");
const RTOL: f32 = 1e-3;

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
    fn pixels(&self) -> Tensor {
        Tensor::from_slice(&gpu(), &self.get("pixels"), &[2, 3, 64, 64]).unwrap()
    }
    fn ids(&self) -> Vec<u32> {
        self.get("ids").iter().map(|&v| v as u32).collect()
    }
    fn check(&self, name: &str, got: &Tensor) {
        let (want, shape) = self.file.f32(name).unwrap();
        assert_eq!(got.shape(), shape.as_slice(), "{name}: shape");
        let atol = 10.0 * self.errors[name] as f32;
        assert_close(name, &got.to_vec().unwrap(), &want, atol, RTOL);
    }
    /// The names after `prefix` of the fixture's tensors that start with it.
    fn names(&self, prefix: &str) -> Vec<String> {
        self.file.names().iter().filter_map(|n| n.strip_prefix(prefix).map(str::to_string)).collect()
    }
}

fn load(file: &str) -> ClipModel {
    ClipModel::load(&gpu(), format!("{DIR}/{file}")).unwrap()
}

#[test]
fn outputs_gradients_and_running_statistics_match_pytorch() {
    let exp = Expected::open();
    let mut model = load("tiny.safetensors");
    let before: HashMap<String, i64> = model.counters().into_iter().collect();
    {
        let _ng = no_grad();
        exp.check("image_eval", &model.encode_image(&exp.pixels()).unwrap());
    }
    model.set_train(true);
    let image = model.encode_image(&exp.pixels()).unwrap();
    let text = model.encode_text(&exp.ids()).unwrap();
    exp.check("image_train", &image);
    exp.check("text", &text);
    let g = gpu();
    let wi = Tensor::from_slice(&g, &exp.get("w_image"), &[2, 32]).unwrap();
    let wt = Tensor::from_slice(&g, &exp.get("w_text"), &[2, 32]).unwrap();
    let loss =
        image.mul(&wi).unwrap().sum_all().unwrap().add(&text.mul(&wt).unwrap().sum_all().unwrap()).unwrap();
    loss.backward().unwrap();
    let params: HashMap<String, Tensor> = model.parameters().into_iter().collect();
    let grads = exp.names("grad.");
    assert!(grads.len() >= 10, "the fixture lists gradients");
    for name in grads {
        exp.check(
            &format!("grad.{name}"),
            &params[&name].grad().unwrap_or_else(|| panic!("{name}: no grad")),
        );
    }
    let buffers: HashMap<String, Tensor> = model.buffers().into_iter().collect();
    for name in exp.names("after.") {
        exp.check(&format!("after.{name}"), &buffers[&name]);
    }
    // One train-mode forward counts one batch, as PyTorch's BatchNorm does.
    for (name, count) in model.counters() {
        assert_eq!(count, before[&name] + 1, "{name}");
    }
}

#[test]
fn pth_nested_pth_and_safetensors_load_the_same_model() {
    let reference = load("tiny.safetensors").state_dict().unwrap();
    let keys: Vec<&str> = reference.names().collect();
    let file = StateDict::load(format!("{DIR}/tiny.safetensors")).unwrap();
    assert_eq!(keys, file.names().collect::<Vec<_>>(), "state_dict() has the checkpoint's keys");
    for file in ["tiny.pth", "tiny_nested.pth"] {
        let sd = load(file).state_dict().unwrap();
        assert_eq!(sd.names().collect::<Vec<_>>(), keys, "{file}: names");
        for (name, t) in reference.iter() {
            assert_eq!(sd.get(name).unwrap(), t, "{file}: {name}");
        }
    }
    let exp = Expected::open();
    let _ng = no_grad();
    let nested = load("tiny_nested.pth");
    exp.check("image_eval", &nested.encode_image(&exp.pixels()).unwrap());
}

#[test]
fn saved_state_dict_reloads_to_the_same_model() {
    let model = load("tiny.pth");
    let sd = model.state_dict().unwrap();
    let bytes = sd.to_safetensors_bytes().unwrap();
    let again = StateDict::from_bytes(&bytes, "saved").unwrap();
    let model2 = ClipModel::from_state_dict(&gpu(), &again).unwrap();
    assert_eq!(model2.config(), model.config());
    let exp = Expected::open();
    let _ng = no_grad();
    assert_eq!(
        model2.encode_text(&exp.ids()).unwrap().to_vec().unwrap(),
        model.encode_text(&exp.ids()).unwrap().to_vec().unwrap()
    );
    let file = StateDict::load(format!("{DIR}/tiny.safetensors")).unwrap();
    for (name, t) in file.iter() {
        assert_eq!(again.get(name).map(|s| &s.data), Some(&t.data), "{name}");
    }
}

#[test]
fn missing_and_mis_shaped_tensors_are_named() {
    let g = gpu();
    let sd = StateDict::load(format!("{DIR}/tiny.safetensors")).unwrap();
    for name in
        ["visual.layer1.1.bn2.running_var", "transformer.resblocks.1.attn.in_proj_bias", "text_projection"]
    {
        let mut missing = sd.clone();
        missing.remove(name);
        let e =
            ClipModel::from_state_dict(&g, &missing).err().expect("missing tensor is an error").to_string();
        assert!(e.contains(name), "{e}");
    }
    let mut wrong = sd.clone();
    let name = "visual.attnpool.q_proj.weight";
    wrong.insert(name, HostTensor::new(&[128, 127], vec![0.0; 128 * 127]).unwrap());
    let e = ClipModel::from_state_dict(&g, &wrong).err().expect("mis-shaped tensor is an error").to_string();
    assert!(e.contains(name) && e.contains("[128, 127]"), "{e}");
}

#[test]
fn bad_inputs_are_errors() {
    let model = load("tiny.safetensors");
    let _ng = no_grad();
    let e = model.encode_text(&[1; 76]).err().unwrap().to_string();
    assert!(e.contains("context length 77"), "{e}");
    let mut ids = vec![0u32; 77];
    ids[3] = 300;
    let e = model.encode_text(&ids).err().unwrap().to_string();
    assert!(e.contains("300") && e.contains("vocabulary of 256"), "{e}");
    let small = Tensor::zeros(&gpu(), &[1, 3, 32, 32]).unwrap();
    let e = model.encode_image(&small).err().unwrap().to_string();
    assert!(e.contains("[N, 3, 64, 64]"), "{e}");
}

/// Records what a model asks for, handing out one-element stand-ins (nothing RN50-sized is
/// allocated).
struct Recorder(Vec<(String, Vec<usize>)>);

impl decisionnce::nn::Weights for Recorder {
    fn parameter(&mut self, name: &str, shape: &[usize]) -> decisionnce::Result<Tensor> {
        self.buffer(name, shape)
    }
    fn buffer(&mut self, name: &str, shape: &[usize]) -> decisionnce::Result<Tensor> {
        self.0.push((name.to_string(), shape.to_vec()));
        Tensor::zeros(&gpu(), &[1])
    }
    fn counter(&mut self, name: &str) -> decisionnce::Result<Option<i64>> {
        self.0.push((name.to_string(), vec![]));
        Ok(None)
    }
}

#[test]
fn rn50_and_rn101_ask_for_exactly_clips_tensors() {
    use decisionnce::clip::ClipConfig;
    for config in [ClipConfig::rn50(), ClipConfig::rn101()] {
        let mut rec = Recorder(Vec::new());
        ClipModel::from_weights(&mut rec, &config).unwrap();
        let mut asked = rec.0;
        asked.sort();
        let mut want: Vec<(String, Vec<usize>)> = config
            .tensors()
            .into_iter()
            .filter(|s| s.name != "logit_scale")
            .map(|s| (s.name, s.shape))
            .collect();
        want.sort();
        assert_eq!(asked, want, "{}", config.name());
    }
}
