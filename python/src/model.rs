//! `decisionnce.Model`: a CLIP-format DecisionNCE model loaded for inference, with the official
//! package's methods, and `decisionnce.RewardCurve`.

use crate::input::{self, Images, Texts};
use crate::{detached, gpu_for, warn};
use engine::clip::{ClipModel, StateDict, Tokenizer};
use engine::decisionnce::{check_frame_count, zero_shot_rewards_of};
use engine::eval::features::{image_features, token_features};
use engine::{AdapterChoice, Gpu};
use numpy::{PyArray1, PyArrayMethods};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use std::path::Path;
use std::sync::OnceLock;

/// A DecisionNCE (CLIP-format) model on the engine, loaded by `decisionnce.load`. Inference
/// only: BatchNorm in eval mode, no gradients. Features come back unnormalised, as the official
/// `encode_image` / `encode_text` return them. Safe to use from several threads at once; each
/// call releases the GIL while the device works.
#[pyclass(frozen, module = "decisionnce")]
pub struct Model {
    model: ClipModel,
    gpu: Gpu,
    /// Made on the first text (once per model; image-only use never builds it).
    tokenizer: OnceLock<Tokenizer>,
    path: String,
}

/// Rows [n, d] as a float32 array.
fn rows<'py>(py: Python<'py>, values: Vec<f32>, d: usize) -> PyResult<Bound<'py, PyAny>> {
    let n = values.len() / d.max(1);
    Ok(PyArray1::from_vec(py, values).reshape([n, d])?.into_any())
}

/// The official reward: `torch.nn.functional.cosine_similarity(image, text, dim=-1)` of features
/// [n, d] and [m, d], pairwise when n == m, broadcast when either is 1 (eps 1e-8 on the product
/// of the norms), in float64.
fn cosine_pairs(image: &[f32], n: usize, text: &[f32], m: usize, d: usize) -> PyResult<Vec<f32>> {
    if n != m && n != 1 && m != 1 {
        return Err(PyValueError::new_err(format!(
            "get_reward pairs each image with its text (or one with many): got {n} images and {m} texts"
        )));
    }
    let row = |x: &[f32], i: usize| x[i * d..(i + 1) * d].iter().map(|&v| v as f64).collect::<Vec<f64>>();
    Ok((0..n.max(m))
        .map(|k| {
            let a = row(image, if n == 1 { 0 } else { k });
            let b = row(text, if m == 1 { 0 } else { k });
            let dot: f64 = a.iter().zip(&b).map(|(x, y)| x * y).sum();
            let norm = |v: &[f64]| v.iter().map(|x| x * x).sum::<f64>().sqrt();
            (dot / (norm(&a) * norm(&b)).max(1e-8)) as f32
        })
        .collect())
}

impl Model {
    /// Reads the checkpoint at `path` and builds the model on the device for `choice`, its
    /// activations in `precision`.
    pub fn load(
        py: Python<'_>,
        path: &Path,
        choice: AdapterChoice,
        precision: engine::Dtype,
    ) -> PyResult<Self> {
        let gpu = gpu_for(py, choice)?;
        let (model, warning) = detached(py, || {
            engine::io::require_file(path)?;
            let sd = StateDict::load(path)?;
            let warning = sd.non_finite_warning();
            let mut model = ClipModel::from_state_dict(&gpu, &sd)?;
            model.set_precision(precision)?;
            Ok((model, warning))
        })?;
        if let Some(w) = warning {
            warn(py, &w)?;
        }
        Ok(Self { model, gpu, tokenizer: OnceLock::new(), path: path.display().to_string() })
    }

    /// The model's tokenizer, built on first use (`text_features` would build one per call).
    fn tokenizer(&self) -> engine::Result<&Tokenizer> {
        if let Some(t) = self.tokenizer.get() {
            return Ok(t);
        }
        let t = Tokenizer::new()?.with_context_length(self.model.config().text.context_length);
        // Two threads may build one each; the first stored is kept.
        Ok(self.tokenizer.get_or_init(|| t))
    }

    fn check_batch(batch_size: usize) -> PyResult<()> {
        if batch_size == 0 {
            return Err(PyValueError::new_err("batch_size must be at least 1"));
        }
        Ok(())
    }

    /// Features [N, D] of images (preprocessed detached) and N.
    fn image_features(
        &self,
        py: Python<'_>,
        images: Images,
        batch_size: usize,
    ) -> PyResult<(Vec<f32>, usize)> {
        Self::check_batch(batch_size)?;
        let n = images.len();
        let r = self.model.config().vision.image_resolution;
        let feats = detached(py, || image_features(&self.model, &images.preprocess(r)?, batch_size, |_| {}))?;
        Ok((feats, n))
    }

    /// Features [N, D] of texts or token ids, and N.
    fn text_features(
        &self,
        py: Python<'_>,
        text: &Bound<'_, PyAny>,
        truncate: bool,
        batch_size: usize,
    ) -> PyResult<(Vec<f32>, usize)> {
        Self::check_batch(batch_size)?;
        let ctx = self.model.config().text.context_length;
        let texts = input::texts_or_ids(py, text, ctx)?;
        detached(py, || {
            let feats = match &texts {
                Texts::Strings(t) => {
                    token_features(&self.model, &self.tokenizer()?.encode_batch(t, truncate)?, batch_size)?
                }
                Texts::Ids(ids) => token_features(&self.model, ids, batch_size)?,
            };
            let n = feats.len() / self.model.config().embed_dim;
            Ok((feats, n))
        })
    }
}

#[pymethods]
impl Model {
    /// Image features, float32 [N, D], unnormalised.
    ///
    /// `image`: a PIL image or a list of them, a path (str or os.PathLike) or a list of paths
    /// (decoded and preprocessed as CLIP does, PIL's bicubic resize reproduced: the same numbers as
    /// `decisionnce embed --image`), or an array by the official package's rule for tensors:
    /// uint8 [H, W, 3] / [N, H, W, 3] or float [3, H, W] / [N, 3, H, W]; values are divided by 255
    /// when the largest is above 10, resized bicubically (PyTorch's, no antialiasing) so the shorter
    /// side is the model's resolution, centre-cropped and normalised with CLIP's mean and std.
    /// `batch_size` images go through the encoder at a time.
    #[pyo3(signature = (image, batch_size = 32))]
    fn encode_image<'py>(
        &self,
        py: Python<'py>,
        image: &Bound<'py, PyAny>,
        batch_size: usize,
    ) -> PyResult<Bound<'py, PyAny>> {
        let images = input::images(py, image)?;
        let (feats, _) = self.image_features(py, images, batch_size)?;
        rows(py, feats, self.model.config().embed_dim)
    }

    /// Text features, float32 [N, D], unnormalised. `text`: a str, a list of str, or an integer
    /// array of token ids [N, context] (as `decisionnce.tokenize` / `clip.tokenize` give). A text
    /// longer than the context is a ValueError unless `truncate`.
    #[pyo3(signature = (text, truncate = false, batch_size = 32))]
    fn encode_text<'py>(
        &self,
        py: Python<'py>,
        text: &Bound<'py, PyAny>,
        truncate: bool,
        batch_size: usize,
    ) -> PyResult<Bound<'py, PyAny>> {
        let (feats, _) = self.text_features(py, text, truncate, batch_size)?;
        rows(py, feats, self.model.config().embed_dim)
    }

    /// The official reward: the cosine similarity of each image's features with its text's,
    /// float32 [N] (`torch.nn.functional.cosine_similarity(encode_image(image),
    /// encode_text(text), dim=-1)`). N images pair with N texts; one text (or one image) pairs
    /// with all.
    #[pyo3(signature = (image, text, truncate = false))]
    fn get_reward<'py>(
        &self,
        py: Python<'py>,
        image: &Bound<'py, PyAny>,
        text: &Bound<'py, PyAny>,
        truncate: bool,
    ) -> PyResult<Bound<'py, PyAny>> {
        let images = input::images(py, image)?;
        let (img, n) = self.image_features(py, images, 32)?;
        let (txt, m) = self.text_features(py, text, truncate, 32)?;
        let cos = cosine_pairs(&img, n, &txt, m, self.model.config().embed_dim)?;
        Ok(PyArray1::from_vec(py, cos).into_any())
    }

    /// The zero-shot reward of a frame sequence for one instruction, as `decisionnce reward`
    /// computes it: r_t = cos(phi(o_t+1), psi(l)) - cos(phi(o_t), psi(l)) for each step, and the
    /// total. `frames`: a folder (its .png / .jpg files sorted by name), a pattern with * or ?, a
    /// list of files, or anything `encode_image` takes, in time order (at least two frames).
    #[pyo3(signature = (frames, text, batch_size = 32, truncate = false))]
    fn reward_curve(
        &self,
        py: Python<'_>,
        frames: &Bound<'_, PyAny>,
        text: &str,
        batch_size: usize,
        truncate: bool,
    ) -> PyResult<RewardCurve> {
        let images = input::frames(py, frames)?;
        detached(py, || check_frame_count(images.len()))?;
        let (img, _) = self.image_features(py, images, batch_size)?;
        let (txt, _) = self.text_features(py, &text.into_pyobject(py)?.into_any(), truncate, 1)?;
        let r = detached(py, || zero_shot_rewards_of(&self.gpu, &img, &txt))?;
        Ok(RewardCurve { total: r.total(), rewards: r.rewards, similarity: r.similarity })
    }

    /// `(encode_image(image), encode_text(text))`, as the official model's forward returns them.
    fn forward<'py>(
        &self,
        py: Python<'py>,
        image: &Bound<'py, PyAny>,
        text: &Bound<'py, PyAny>,
    ) -> PyResult<(Bound<'py, PyAny>, Bound<'py, PyAny>)> {
        Ok((self.encode_image(py, image, 32)?, self.encode_text(py, text, false, 32)?))
    }

    fn __call__<'py>(
        &self,
        py: Python<'py>,
        image: &Bound<'py, PyAny>,
        text: &Bound<'py, PyAny>,
    ) -> PyResult<(Bound<'py, PyAny>, Bound<'py, PyAny>)> {
        self.forward(py, image, text)
    }

    /// The model itself: it always runs in eval mode (kept for code that calls `model.eval()`).
    fn eval(slf: Py<Self>) -> Py<Self> {
        slf
    }

    /// The joint embedding size D.
    #[getter]
    fn embed_dim(&self) -> usize {
        self.model.config().embed_dim
    }

    /// The input resolution images are preprocessed to (224 for RN50).
    #[getter]
    fn image_resolution(&self) -> usize {
        self.model.config().vision.image_resolution
    }

    /// Token ids per text (77 for CLIP).
    #[getter]
    fn context_length(&self) -> usize {
        self.model.config().text.context_length
    }

    /// The architecture read off the checkpoint's shapes (e.g. "RN50").
    #[getter]
    fn name(&self) -> String {
        self.model.config().name().to_string()
    }

    /// The checkpoint file the model was loaded from.
    #[getter]
    fn path(&self) -> String {
        self.path.clone()
    }

    /// The adapter the model runs on (name, backend, type, driver).
    #[getter]
    fn device(&self) -> String {
        self.gpu.adapter_description()
    }

    /// How the encoders store their activations: "f32" or "f16" (`load(precision=...)`).
    #[getter]
    fn precision(&self) -> &'static str {
        self.model.precision().name()
    }

    fn __repr__(&self) -> String {
        format!(
            "decisionnce.Model('{}', {}, embed_dim={}, resolution={}, precision={}, device='{}')",
            self.path,
            self.model.config().name(),
            self.model.config().embed_dim,
            self.model.config().vision.image_resolution,
            self.model.precision(),
            self.gpu.adapter_description()
        )
    }
}

/// A frame sequence's zero-shot rewards for one instruction (`Model.reward_curve`).
#[pyclass(frozen, module = "decisionnce")]
pub struct RewardCurve {
    rewards: Vec<f32>,
    similarity: Vec<f32>,
    total: f32,
}

#[pymethods]
impl RewardCurve {
    /// r_t = cos(phi(o_t+1), psi(l)) - cos(phi(o_t), psi(l)), float32 [T - 1].
    #[getter]
    fn rewards<'py>(&self, py: Python<'py>) -> Bound<'py, PyAny> {
        PyArray1::from_slice(py, &self.rewards).into_any()
    }

    /// cos(phi(o_t), psi(l)) for every frame, float32 [T].
    #[getter]
    fn similarity<'py>(&self, py: Python<'py>) -> Bound<'py, PyAny> {
        PyArray1::from_slice(py, &self.similarity).into_any()
    }

    /// The sum of the rewards: cos(last frame) - cos(first frame).
    #[getter]
    fn total(&self) -> f32 {
        self.total
    }

    fn __len__(&self) -> usize {
        self.rewards.len()
    }

    fn __repr__(&self) -> String {
        format!("decisionnce.RewardCurve({} steps, total={:.6})", self.rewards.len(), self.total)
    }
}
