//! The `decisionnce` Python module: DecisionNCE's encoders, zero-shot rewards and objective on the
//! engine, under the official package's names (`load`, `Model.encode_image`, `Model.encode_text`,
//! `Model.get_reward`), for robot-learning code to import in place of the PyTorch package.
//!
//! Every call converts its Python inputs to host values while attached to the interpreter, then
//! detaches (releases the GIL) for the device work, so one `Model` serves several Python threads.
//! Engine errors become `FileNotFoundError` (a missing file), `ValueError` (shapes, dtypes,
//! values, unreadable files) or `RuntimeError` (the device) with the engine's message; a panic
//! is caught and raised as `RuntimeError` rather than crossing into Python.

mod input;
mod model;

use engine::clip::Tokenizer;
use engine::decisionnce::{DEFAULT_LOGIT_SCALE, Objective, Variant};
use engine::info::{AdapterReport, LimitValue, adapters_found};
use engine::{AdapterChoice, Error, Gpu};
use numpy::{PyArray1, PyArrayMethods};
use pyo3::exceptions::{PyFileNotFoundError, PyOSError, PyPermissionError, PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::PathBuf;
use std::sync::Mutex;

/// The names `load` resolves in the cache, as the official package names its releases.
const MODEL_NAMES: [&str; 2] = ["DecisionNCE-P", "DecisionNCE-T"];
/// The environment variable naming another cache folder, searched first.
const CACHE_ENV: &str = "DECISIONNCE_CACHE";

/// An engine error as the Python exception a caller expects, with the engine's message.
pub(crate) fn py_err(e: Error) -> PyErr {
    let msg = e.to_string();
    match &e {
        Error::Io { source, .. } => match source.kind() {
            std::io::ErrorKind::NotFound => PyFileNotFoundError::new_err(msg),
            std::io::ErrorKind::PermissionDenied => PyPermissionError::new_err(msg),
            _ => PyOSError::new_err(msg),
        },
        Error::Shape { .. } | Error::Invalid { .. } => PyValueError::new_err(msg),
        Error::NoAdapter(_)
        | Error::Device { .. }
        | Error::TooLarge { .. }
        | Error::Autograd(_)
        | Error::Gpu(_) => PyRuntimeError::new_err(msg),
    }
}

/// Runs `f` detached from the interpreter (other Python threads run meanwhile); its error becomes
/// the matching Python exception and a panic a `RuntimeError`.
pub(crate) fn detached<T: Send>(py: Python<'_>, f: impl FnOnce() -> engine::Result<T> + Send) -> PyResult<T> {
    py.detach(|| match catch_unwind(AssertUnwindSafe(f)) {
        Ok(r) => r.map_err(py_err),
        Err(panic) => {
            let what = panic
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| panic.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "unknown".into());
            Err(PyRuntimeError::new_err(format!("internal error in the engine: {what}")))
        }
    })
}

/// Emits a Python `UserWarning`.
pub(crate) fn warn(py: Python<'_>, message: &str) -> PyResult<()> {
    let text = std::ffi::CString::new(message.replace('\0', " ")).expect("no NUL left");
    let category = py.get_type::<pyo3::exceptions::PyUserWarning>();
    PyErr::warn(py, category.as_any(), &text, 1)
}

/// `auto`, `gpu`, `software`, and the names PyTorch code passes: `cuda`, `cuda:N` (a GPU) and
/// `cpu` (the software adapter). Anything else with a `str()` (a `torch.device`) is read by it.
pub(crate) fn parse_device(device: &Bound<'_, PyAny>) -> PyResult<AdapterChoice> {
    let s = device.str()?.to_string();
    let lower = s.trim().to_ascii_lowercase();
    if lower == "cuda" || lower.starts_with("cuda:") {
        return Ok(AdapterChoice::Gpu);
    }
    AdapterChoice::parse(&lower).map_err(|_| {
        PyValueError::new_err(format!(
            "unknown device '{s}': expected auto, gpu or software (cuda and cpu name gpu and software)"
        ))
    })
}

/// The adapter a call's `device` names; when it is `None`, `$DECISIONNCE_ADAPTER` (as the CLI
/// reads it), else `auto`.
fn choice_of(device: Option<&Bound<'_, PyAny>>) -> PyResult<AdapterChoice> {
    match device {
        Some(d) => parse_device(d),
        None => AdapterChoice::from_env().map_err(py_err),
    }
}

/// One device per adapter choice for the whole process, shared by every model and call (so
/// pipelines compile once). A new device's fallback note becomes a warning.
pub(crate) fn gpu_for(py: Python<'_>, choice: AdapterChoice) -> PyResult<Gpu> {
    static GPUS: Mutex<Vec<(AdapterChoice, Gpu)>> = Mutex::new(Vec::new());
    let (gpu, created) = detached(py, || {
        let mut gpus = GPUS.lock().unwrap_or_else(|p| p.into_inner());
        if let Some((_, g)) = gpus.iter().find(|(c, _)| *c == choice) {
            return Ok((g.clone(), false));
        }
        let g = Gpu::new(choice)?;
        gpus.push((choice, g.clone()));
        Ok((g, true))
    })?;
    if created && let Some(note) = gpu.fallback_note() {
        warn(py, note)?;
    }
    Ok(gpu)
}

/// The checkpoint `name_or_path` names: a released model's name looked up in the cache folders
/// (`$DECISIONNCE_CACHE`, then `~/.cache/DecisionNCE`), or a path.
fn resolve(name_or_path: &Bound<'_, PyAny>) -> PyResult<PathBuf> {
    let path: PathBuf = name_or_path.extract()?;
    let name = path.to_string_lossy().into_owned();
    if !MODEL_NAMES.contains(&name.as_str()) {
        if !path.exists() {
            return Err(PyFileNotFoundError::new_err(format!(
                "{name}: no such file (not one of the model names either: {})",
                MODEL_NAMES.join(", ")
            )));
        }
        return Ok(path);
    }
    let mut dirs = Vec::new();
    if let Some(dir) = std::env::var_os(CACHE_ENV).filter(|d| !d.is_empty()) {
        dirs.push(PathBuf::from(dir));
    }
    if let Some(home) = std::env::var_os("HOME").filter(|h| !h.is_empty()) {
        dirs.push(PathBuf::from(home).join(".cache").join("DecisionNCE"));
    }
    let candidates: Vec<PathBuf> = dirs.iter().map(|d| d.join(&name)).collect();
    if let Some(found) = candidates.iter().find(|p| p.is_file()) {
        return Ok(found.clone());
    }
    let looked: Vec<String> = candidates.iter().map(|p| p.display().to_string()).collect();
    Err(PyFileNotFoundError::new_err(format!(
        "{name} is not in the cache (looked for {}). Nothing is downloaded: put the released checkpoint \
         there under the name {name}, with no extension, as the official package caches it (a .pth \
         as released, or a safetensors file from `decisionnce checkpoint convert`), set {CACHE_ENV} \
         to the folder that holds it, or pass its path to load()",
        if looked.is_empty() {
            "nowhere: neither HOME nor DECISIONNCE_CACHE is set".into()
        } else {
            looked.join(", ")
        }
    )))
}

/// Loads a model for inference (BatchNorm in eval mode).
///
/// `name_or_path` is "DecisionNCE-P" or "DecisionNCE-T" (looked up in `$DECISIONNCE_CACHE`, then
/// `~/.cache/DecisionNCE`, where the official package caches them; nothing is downloaded), or the
/// path of any checkpoint `decisionnce embed` loads: a `.pth` (plain, or nested as DecisionNCE
/// releases it) or a safetensors file. `device` is "auto" (a GPU when there is one, else the
/// software adapter, with a warning), "gpu" or "software"; "cuda" and "cpu" are read as "gpu" and
/// "software"; left out, `$DECISIONNCE_ADAPTER` or "auto". `precision` is "f32" or "f16" (the
/// encoders' activations, accumulating in f32; features come back float32 either way; f16 needs
/// the adapter's SHADER_F16). Tensors holding NaN or infinities give a warning.
#[pyfunction]
#[pyo3(signature = (name_or_path, device = None, precision = "f32"))]
fn load(
    py: Python<'_>,
    name_or_path: &Bound<'_, PyAny>,
    device: Option<&Bound<'_, PyAny>>,
    precision: &str,
) -> PyResult<model::Model> {
    let choice = choice_of(device)?;
    let precision = engine::Dtype::parse(precision).map_err(py_err)?;
    let path = resolve(name_or_path)?;
    model::Model::load(py, &path, choice, precision)
}

/// The model names `load` resolves in the cache: ["DecisionNCE-P", "DecisionNCE-T"].
#[pyfunction]
fn available_models() -> Vec<&'static str> {
    MODEL_NAMES.to_vec()
}

/// What `decisionnce info` says, as a dict: the adapters found, the chosen one (its description,
/// name, backend, device type, driver, whether it is the software adapter, the fallback note),
/// the features the engine uses (supported / enabled), the precisions its kernels run in, the
/// cooperative-matrix shapes (strings, empty without the feature), the key limits (bytes,
/// counts) and the matmul kernel family.
#[pyfunction]
#[pyo3(signature = (device = None))]
fn adapter_info<'py>(py: Python<'py>, device: Option<&Bound<'py, PyAny>>) -> PyResult<Bound<'py, PyDict>> {
    let choice = choice_of(device)?;
    let gpu = gpu_for(py, choice)?;
    let r = detached(py, || Ok(AdapterReport::gather(&gpu, adapters_found())))?;
    let d = PyDict::new(py);
    d.set_item("adapters", PyList::new(py, &r.adapters)?)?;
    d.set_item("choice", choice.to_string())?;
    d.set_item("chosen", &r.chosen)?;
    d.set_item("name", &r.name)?;
    d.set_item("backend", &r.backend)?;
    d.set_item("device_type", &r.device_type)?;
    d.set_item("driver", &r.driver)?;
    d.set_item("software", r.software)?;
    d.set_item("fallback_note", &r.fallback_note)?;
    d.set_item("gl_hint", &r.gl_hint)?;
    let features = PyDict::new(py);
    for f in &r.features {
        let one = PyDict::new(py);
        one.set_item("supported", f.supported)?;
        one.set_item("enabled", f.enabled)?;
        features.set_item(f.name, one)?;
    }
    d.set_item("features", features)?;
    d.set_item("precisions", r.precisions.iter().map(|p| p.name()).collect::<Vec<_>>())?;
    d.set_item("cooperative_matrix", r.matrix_shapes.iter().map(|s| s.to_string()).collect::<Vec<_>>())?;
    let limits = PyDict::new(py);
    for (name, value) in &r.limits {
        match *value {
            LimitValue::Mebibytes(b) | LimitValue::Kibibytes(b) | LimitValue::Count(b) => {
                limits.set_item(*name, b)?
            }
            LimitValue::Size3(s) => limits.set_item(*name, s.to_vec())?,
            LimitValue::Range(lo, hi) => limits.set_item(*name, (lo, hi))?,
        }
    }
    d.set_item("limits", limits)?;
    d.set_item("matmul_kernel", r.matmul_kernel)?;
    Ok(d)
}

/// The DecisionNCE objective as a backend for other training code: the loss of visual embeddings
/// [B, F, D] (frames in time order) against text embeddings [B, D], and its gradients, exactly as
/// `decisionnce loss` computes them. `variant` is "t" / "decisionnce-t", "p" / "decisionnce-p" or
/// "clip"; `logit_scale` multiplies the cosine similarities. Returns (loss, grad_visual,
/// grad_text) as a float and float32 arrays of the inputs' shapes. Non-finite values, all-zero
/// rows that must be normalised, mismatched shapes and a non-finite result are `ValueError`s
/// naming the rows.
#[pyfunction]
#[pyo3(signature = (visual, text, variant = "t", logit_scale = 100.0, device = None))]
fn loss<'py>(
    py: Python<'py>,
    visual: &Bound<'py, PyAny>,
    text: &Bound<'py, PyAny>,
    variant: &str,
    logit_scale: f32,
    device: Option<&Bound<'py, PyAny>>,
) -> PyResult<(f32, Bound<'py, PyAny>, Bound<'py, PyAny>)> {
    let variant = Variant::parse(variant).map_err(py_err)?;
    let (v, vshape) = input::float_array(py, visual, "visual")?;
    let (t, tshape) = input::float_array(py, text, "text")?;
    let choice = choice_of(device)?;
    let gpu = gpu_for(py, choice)?;
    let frames = vshape.get(1).copied().unwrap_or(2);
    let obj = Objective::new(variant).with_frames(frames).with_logit_scale(logit_scale);
    let r = detached(py, || {
        let r = obj.evaluate(&gpu, (&v, &vshape), (&t, &tshape))?;
        r.check(&obj)?;
        Ok(r)
    })?;
    let gv = PyArray1::from_vec(py, r.grad_visual).reshape(vshape)?.into_any();
    let gt = PyArray1::from_vec(py, r.grad_text).reshape(tshape)?.into_any();
    Ok((r.loss, gv, gt))
}

/// What `Model.encode_image` feeds the encoder for `image` at `resolution`: float32
/// [N, 3, resolution, resolution], by the same rules (files and PIL images as CLIP preprocesses
/// them, arrays by the official package's rule for tensors; see `Model.encode_image`).
#[pyfunction]
#[pyo3(signature = (image, resolution = 224))]
fn preprocess<'py>(
    py: Python<'py>,
    image: &Bound<'py, PyAny>,
    resolution: usize,
) -> PyResult<Bound<'py, PyAny>> {
    let images = input::images(py, image)?;
    let n = images.len();
    let pixels = detached(py, || images.preprocess(resolution))?;
    Ok(PyArray1::from_vec(py, pixels).reshape([n, 3, resolution, resolution])?.into_any())
}

// The default above is spelled out for the Python signature; it is the objective's.
const _: () = assert!(DEFAULT_LOGIT_SCALE == 100.0);

/// CLIP's token ids of texts, as `clip.tokenize` gives them: int64 [N, 77] (start 49406, end
/// 49407, zero padded). Text over 77 tokens is a `ValueError` unless `truncate`.
#[pyfunction]
#[pyo3(signature = (texts, truncate = false))]
fn tokenize<'py>(py: Python<'py>, texts: &Bound<'py, PyAny>, truncate: bool) -> PyResult<Bound<'py, PyAny>> {
    let texts = input::texts(texts)?;
    let (ids, ctx) = detached(py, || {
        let tok = Tokenizer::new()?;
        Ok((tok.encode_batch(&texts, truncate)?, tok.context_length()))
    })?;
    let ids: Vec<i64> = ids.into_iter().map(i64::from).collect();
    Ok(PyArray1::from_vec(py, ids).reshape([texts.len(), ctx])?.into_any())
}

/// DecisionNCE's encoders, zero-shot rewards and objective on a GPU-portable WGSL compute engine.
#[pymodule(name = "decisionnce")]
mod decisionnce_module {
    #[pymodule_export]
    use super::{adapter_info, available_models, load, loss, preprocess, tokenize};
    #[pymodule_export]
    use crate::model::{Model, RewardCurve};

    #[pymodule_init]
    fn init(m: &pyo3::Bound<'_, pyo3::types::PyModule>) -> pyo3::PyResult<()> {
        use pyo3::types::PyModuleMethods;
        m.add("__version__", env!("CARGO_PKG_VERSION"))
    }
}
