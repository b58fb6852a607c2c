//! Python inputs as host values, read while attached to the interpreter; the work on them (image
//! decoding and preprocessing) runs later, detached.
//!
//! Images: a path (`str` or `os.PathLike`: the file is decoded and preprocessed as `embed --image`
//! does, PIL's bicubic resize reproduced), a PIL image (its pixels, preprocessed the same way), a
//! list or tuple of those, or an array: uint8 [H, W, 3] / [N, H, W, 3] (robot frames) or float
//! [3, H, W] / [N, 3, H, W], by the official package's rule for arrays
//! ([`engine::clip::preprocess_array`]). Texts: a `str`, a list or tuple of them, or an integer
//! array of token ids [N, context] / [context] (what `clip.tokenize` gives).

use engine::clip::{preprocess, preprocess_array, preprocess_file};
use engine::io::expand_frames;
use image::{DynamicImage, ImageBuffer};
use numpy::{PyArrayDescrMethods, PyArrayDyn, PyArrayMethods, PyUntypedArray, PyUntypedArrayMethods};
use pyo3::exceptions::{PyTypeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyList, PyString, PyTuple};
use std::path::PathBuf;

/// Images waiting to be preprocessed.
pub enum Images {
    /// Files and decoded images, in order.
    Items(Vec<Item>),
    /// Values [n, 3, h, w] for the array rule.
    Array { values: Vec<f32>, n: usize, h: usize, w: usize },
}

pub enum Item {
    File(PathBuf),
    Image(DynamicImage),
}

impl Images {
    /// How many images.
    pub fn len(&self) -> usize {
        match self {
            Images::Items(items) => items.len(),
            Images::Array { n, .. } => *n,
        }
    }

    /// Preprocessed pixels [N, 3, R, R].
    pub fn preprocess(self, resolution: usize) -> engine::Result<Vec<f32>> {
        match self {
            Images::Items(items) => {
                let mut pixels = Vec::with_capacity(items.len() * 3 * resolution * resolution);
                for item in items {
                    pixels.extend(match item {
                        Item::File(p) => {
                            engine::io::require_file(&p)?;
                            preprocess_file(&p, resolution)?
                        }
                        Item::Image(img) => preprocess(&img, resolution)?,
                    });
                }
                Ok(pixels)
            }
            Images::Array { values, n, h, w } => preprocess_array(&values, n, h, w, resolution),
        }
    }
}

fn is_path(obj: &Bound<'_, PyAny>) -> bool {
    obj.is_instance_of::<PyString>() || obj.hasattr("__fspath__").unwrap_or(false)
}

/// Whether `obj` is a PIL image (only when PIL is imported: an object cannot be one otherwise).
fn is_pil_image(py: Python<'_>, obj: &Bound<'_, PyAny>) -> PyResult<bool> {
    let modules = py.import("sys")?.getattr("modules")?;
    match modules.get_item("PIL.Image") {
        Ok(m) => obj.is_instance(&m.getattr("Image")?),
        Err(_) => Ok(false),
    }
}

/// A PIL image's pixels. L, LA, RGB and RGBA are taken as they are; other modes are converted by
/// PIL first: to RGBA when they carry transparency, "1" to L, the rest to RGB.
fn pil_image(obj: &Bound<'_, PyAny>) -> PyResult<DynamicImage> {
    let mode: String = obj.getattr("mode")?.extract()?;
    let target = match mode.as_str() {
        "L" | "LA" | "RGB" | "RGBA" => None,
        "1" => Some("L"),
        "La" => Some("LA"),
        "RGBa" | "PA" => Some("RGBA"),
        _ if obj.getattr("info")?.contains("transparency")? => Some("RGBA"),
        _ => Some("RGB"),
    };
    let img = match target {
        Some(t) => obj.call_method1("convert", (t,))?,
        None => obj.clone(),
    };
    let mode: String = img.getattr("mode")?.extract()?;
    let (w, h): (u32, u32) = img.getattr("size")?.extract()?;
    let data: Vec<u8> = img.call_method0("tobytes")?.extract()?;
    let bad = PyValueError::new_err(format!("a {w}x{h} PIL image in mode {mode} with {} bytes", data.len()));
    let dynamic = match mode.as_str() {
        "L" => ImageBuffer::from_raw(w, h, data).map(DynamicImage::ImageLuma8),
        "LA" => ImageBuffer::from_raw(w, h, data).map(DynamicImage::ImageLumaA8),
        "RGB" => ImageBuffer::from_raw(w, h, data).map(DynamicImage::ImageRgb8),
        _ => ImageBuffer::from_raw(w, h, data).map(DynamicImage::ImageRgba8),
    };
    dynamic.ok_or(bad)
}

/// `numpy.asarray(obj)`; a scalar (what numpy makes of an object it cannot read as an array) is
/// a `TypeError` saying what `what` takes.
fn as_array<'py>(
    py: Python<'py>,
    obj: &Bound<'py, PyAny>,
    what: &str,
) -> PyResult<Bound<'py, PyUntypedArray>> {
    let arr = py.import("numpy")?.call_method1("asarray", (obj,))?.cast_into::<PyUntypedArray>()?;
    if arr.ndim() == 0 {
        return Err(PyTypeError::new_err(format!(
            "{what}, got {}",
            obj.get_type().name().map(|n| n.to_string()).unwrap_or_default()
        )));
    }
    Ok(arr)
}

fn dtype_name(arr: &Bound<'_, PyUntypedArray>) -> String {
    arr.dtype().str().map(|s| s.to_string()).unwrap_or_else(|_| "?".into())
}

/// An array's values as f32 in C order, with its shape, when it is float32 or float64.
fn floats(arr: &Bound<'_, PyUntypedArray>) -> Option<(Vec<f32>, Vec<usize>)> {
    let shape = arr.shape().to_vec();
    if let Ok(a) = arr.cast::<PyArrayDyn<f32>>() {
        return Some((a.readonly().as_array().iter().copied().collect(), shape));
    }
    if let Ok(a) = arr.cast::<PyArrayDyn<f64>>() {
        return Some((a.readonly().as_array().iter().map(|&v| v as f32).collect(), shape));
    }
    None
}

/// A float32 or float64 array-like as f32 values in C order and its shape.
pub fn float_array(py: Python<'_>, obj: &Bound<'_, PyAny>, name: &str) -> PyResult<(Vec<f32>, Vec<usize>)> {
    let arr = as_array(py, obj, &format!("{name} is a float array"))?;
    floats(&arr).ok_or_else(|| {
        PyValueError::new_err(format!(
            "{name} must be a float32 or float64 array, got dtype {}",
            dtype_name(&arr)
        ))
    })
}

const IMAGE_ARRAYS: &str = "image arrays are uint8 [H, W, 3] or [N, H, W, 3], or float32/float64 \
                            [3, H, W] or [N, 3, H, W]";

/// An image array for the official rule: uint8 channels-last or float channels-first.
fn image_array(py: Python<'_>, obj: &Bound<'_, PyAny>) -> PyResult<Images> {
    let arr = as_array(py, obj, "images are paths, PIL images, lists of them or arrays")?;
    let shape = arr.shape().to_vec();
    if let Ok(a) = arr.cast::<PyArrayDyn<u8>>() {
        let (n, h, w) = match shape[..] {
            [h, w, 3] => (1, h, w),
            [n, h, w, 3] => (n, h, w),
            _ => {
                return Err(PyValueError::new_err(format!(
                    "{IMAGE_ARRAYS}; got a uint8 array of shape {shape:?}"
                )));
            }
        };
        let hwc: Vec<u8> = a.readonly().as_array().iter().copied().collect();
        let mut values = vec![0.0f32; hwc.len()];
        let plane = h * w;
        for (src, dst) in hwc.chunks(3 * plane).zip(values.chunks_mut(3 * plane)) {
            for (i, px) in src.chunks(3).enumerate() {
                for (ch, &v) in px.iter().enumerate() {
                    dst[ch * plane + i] = v as f32;
                }
            }
        }
        return Ok(Images::Array { values, n, h, w });
    }
    let Some((values, shape)) = floats(&arr) else {
        return Err(PyValueError::new_err(format!("{IMAGE_ARRAYS}; got dtype {}", dtype_name(&arr))));
    };
    let (n, h, w) = match shape[..] {
        [3, h, w] => (1, h, w),
        [n, 3, h, w] => (n, h, w),
        _ => {
            return Err(PyValueError::new_err(format!(
                "{IMAGE_ARRAYS}; got a float array of shape {shape:?}"
            )));
        }
    };
    Ok(Images::Array { values, n, h, w })
}

/// One path or PIL image.
fn item(py: Python<'_>, obj: &Bound<'_, PyAny>) -> PyResult<Option<Item>> {
    if is_path(obj) {
        return Ok(Some(Item::File(obj.extract()?)));
    }
    if is_pil_image(py, obj)? {
        return Ok(Some(Item::Image(pil_image(obj)?)));
    }
    Ok(None)
}

/// Images from what `encode_image` accepts (see the module comment).
pub fn images(py: Python<'_>, obj: &Bound<'_, PyAny>) -> PyResult<Images> {
    if let Some(one) = item(py, obj)? {
        return Ok(Images::Items(vec![one]));
    }
    if obj.is_instance_of::<PyList>() || obj.is_instance_of::<PyTuple>() {
        let mut items = Vec::new();
        for (i, x) in obj.try_iter()?.enumerate() {
            let x = x?;
            let got = item(py, &x)?.ok_or_else(|| {
                PyTypeError::new_err(format!(
                    "item {i} of the list is a {}: a list holds PIL images or paths (stack arrays into \
                     one [N, H, W, 3] or [N, 3, H, W] array)",
                    x.get_type().name().map(|n| n.to_string()).unwrap_or_default()
                ))
            })?;
            items.push(got);
        }
        if items.is_empty() {
            return Err(PyValueError::new_err("no images: the list is empty"));
        }
        return Ok(Images::Items(items));
    }
    image_array(py, obj)
}

/// Frames for a reward curve: a folder, a pattern with `*` / `?` or a file (or a list of those),
/// expanded as `reward --frames` expands them; anything else as [`images`].
pub fn frames(py: Python<'_>, obj: &Bound<'_, PyAny>) -> PyResult<Images> {
    let args: Option<Vec<PathBuf>> = if is_path(obj) {
        Some(vec![obj.extract()?])
    } else if obj.is_instance_of::<PyList>() || obj.is_instance_of::<PyTuple>() {
        let all: Vec<Bound<'_, PyAny>> = obj.try_iter()?.collect::<PyResult<_>>()?;
        if !all.is_empty() && all.iter().all(is_path) {
            Some(all.iter().map(|x| x.extract()).collect::<PyResult<_>>()?)
        } else {
            None
        }
    } else {
        None
    };
    let Some(args) = args else {
        return images(py, obj);
    };
    let mut files = Vec::new();
    for a in &args {
        let expanded = crate::detached(py, || expand_frames(&a.to_string_lossy()))?;
        files.extend(expanded.into_iter().map(Item::File));
    }
    Ok(Images::Items(files))
}

/// Texts: a `str`, or a list or tuple of them.
pub fn texts(obj: &Bound<'_, PyAny>) -> PyResult<Vec<String>> {
    if let Ok(s) = obj.extract::<String>() {
        return Ok(vec![s]);
    }
    if obj.is_instance_of::<PyList>() || obj.is_instance_of::<PyTuple>() {
        let texts: Vec<String> =
            obj.extract().map_err(|_| PyTypeError::new_err("a list of texts holds only str"))?;
        if texts.is_empty() {
            return Err(PyValueError::new_err("no texts: the list is empty"));
        }
        return Ok(texts);
    }
    Err(PyTypeError::new_err(format!(
        "{TEXTS}, got {}",
        obj.get_type().name().map(|n| n.to_string()).unwrap_or_default()
    )))
}

const TEXTS: &str = "texts are a str or a list of str (or an integer array of token ids)";

/// What `encode_text` takes.
pub enum Texts {
    Strings(Vec<String>),
    /// Token ids, `context_length` per sequence.
    Ids(Vec<u32>),
}

/// Texts, or token ids [N, context] / [context] as an integer array.
pub fn texts_or_ids(py: Python<'_>, obj: &Bound<'_, PyAny>, context: usize) -> PyResult<Texts> {
    if obj.is_instance_of::<PyString>() || obj.is_instance_of::<PyList>() || obj.is_instance_of::<PyTuple>() {
        return texts(obj).map(Texts::Strings);
    }
    let arr = as_array(py, obj, TEXTS)?;
    let kind = arr.dtype().kind();
    if kind != b'i' && kind != b'u' {
        return Err(PyValueError::new_err(format!(
            "texts are a str or a list of str, or an integer array of token ids; got an array of dtype {}",
            dtype_name(&arr)
        )));
    }
    let shape = arr.shape().to_vec();
    if !matches!(shape[..], [c] | [_, c] if c == context) || arr.len() == 0 {
        return Err(PyValueError::new_err(format!(
            "token ids must be [N, {context}] or [{context}] for this model, got shape {shape:?}"
        )));
    }
    let wide = arr.call_method1("astype", ("int64",))?;
    let wide = wide.cast::<PyArrayDyn<i64>>()?;
    let ids: Vec<i64> = wide.readonly().as_array().iter().copied().collect();
    if let Some(bad) = ids.iter().find(|&&v| !(0..=u32::MAX as i64).contains(&v)) {
        return Err(PyValueError::new_err(format!("token id {bad} is not a valid id")));
    }
    Ok(Texts::Ids(ids.into_iter().map(|v| v as u32).collect()))
}
