//! CLIP's image preprocessing, as open_clip's eval transform does it on a PIL image: resize the
//! shorter side to the model resolution with PIL's bicubic filter, center crop, scale to [0, 1],
//! normalise with CLIP's mean and std. The result is f32 [3, H, W].
//!
//! The resize reproduces Pillow's `Image.resize(..., BICUBIC)` to the bit: its separable two-pass
//! convolution (horizontal pass first), its support widened by the scale factor when downscaling
//! (the antialiasing torchvision gets from PIL), its 22-bit fixed-point weights and its rounding to
//! 8 bits after each pass. Images with alpha are resized premultiplied and the alpha is then
//! dropped, as PIL does for RGBA and LA. Checked against Pillow 13 on random images: landscape and
//! square images (the shorter side is the height, so both axes scale alike) match bit for bit.
//! Pillow 13 runs the vertical pass first for some images whose height shrinks more than their
//! width; for portrait images that changes some pixels (by one level or, on noise, more) and is
//! not reproduced here. What else can differ from PIL is decoding: JPEG decoders differ by a level
//! or so per pixel, 16-bit PNGs are reduced to 8 bits by rounding, and palette PNGs (which PIL
//! resizes with nearest-neighbour sampling) are expanded and resized bicubically.
//!
//! Arrays of pixel values follow another rule, the official DecisionNCE package's for tensors
//! ([`preprocess_array`]): float values, divided by 255 when the largest is above 10, resized with
//! PyTorch's bicubic interpolation (no antialiasing), centre-cropped and normalised.

use crate::{Error, Result};
use image::DynamicImage;
use std::path::Path;

/// CLIP's per-channel mean (OpenAI's training set).
pub const CLIP_MEAN: [f32; 3] = [0.481_454_66, 0.457_827_5, 0.408_210_73];
/// CLIP's per-channel standard deviation.
pub const CLIP_STD: [f32; 3] = [0.268_629_54, 0.261_302_6, 0.275_777_1];

const OP: &str = "preprocess";

/// An 8-bit image with `channels` interleaved channels.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Pixels {
    pub width: usize,
    pub height: usize,
    pub channels: usize,
    pub data: Vec<u8>,
}

impl Pixels {
    pub fn new(width: usize, height: usize, channels: usize, data: Vec<u8>) -> Result<Self> {
        if data.len() != width * height * channels {
            return Err(Error::shape(
                OP,
                format!(
                    "{width}x{height}x{channels} pixels need {} bytes, got {}",
                    width * height * channels,
                    data.len()
                ),
            ));
        }
        Ok(Pixels { width, height, channels, data })
    }
}

/// Reads an image file (PNG or JPEG) by the one decoding rule of [`crate::io::image`] (which
/// the data pipeline's frames follow too): a truncated file is an error naming it.
pub fn load_image(path: impl AsRef<Path>) -> Result<DynamicImage> {
    crate::io::image::read_image(path.as_ref())
}

/// Reads and preprocesses an image file: f32 [3, resolution, resolution].
pub fn preprocess_file(path: impl AsRef<Path>, resolution: usize) -> Result<Vec<f32>> {
    preprocess(&load_image(path)?, resolution)
}

/// Reads and preprocesses image files: f32 [N, 3, resolution, resolution], in the order given.
pub fn preprocess_files<P: AsRef<Path>>(paths: &[P], resolution: usize) -> Result<Vec<f32>> {
    let mut pixels = Vec::with_capacity(paths.len() * 3 * resolution * resolution);
    for p in paths {
        pixels.extend(preprocess_file(p, resolution)?);
    }
    Ok(pixels)
}

/// Preprocesses a decoded image: f32 [3, resolution, resolution].
pub fn preprocess(img: &DynamicImage, resolution: usize) -> Result<Vec<f32>> {
    if resolution == 0 {
        return Err(Error::invalid(OP, "resolution must be positive"));
    }
    let (w, h) = (img.width() as usize, img.height() as usize);
    if w == 0 || h == 0 {
        return Err(Error::invalid(OP, format!("empty image ({w}x{h})")));
    }
    // PIL keeps the mode through resize and crop and converts to RGB last; with alpha it
    // resizes premultiplied ("RGBa", "La").
    let (pixels, alpha) = match img {
        DynamicImage::ImageLuma8(i) => (Pixels::new(w, h, 1, i.as_raw().clone())?, false),
        DynamicImage::ImageLumaA8(i) => (Pixels::new(w, h, 2, i.as_raw().clone())?, true),
        DynamicImage::ImageRgb8(i) => (Pixels::new(w, h, 3, i.as_raw().clone())?, false),
        DynamicImage::ImageRgba8(i) => (Pixels::new(w, h, 4, i.as_raw().clone())?, true),
        other if other.color().has_alpha() => (Pixels::new(w, h, 4, other.to_rgba8().into_raw())?, true),
        other => (Pixels::new(w, h, 3, other.to_rgb8().into_raw())?, false),
    };
    let (nw, nh) = shorter_side_size(w, h, resolution);
    // PIL returns an unchanged copy when the size is already right, before any premultiplication.
    let resized = if (nw, nh) == (w, h) {
        pixels
    } else if alpha {
        unpremultiply(&resize_bicubic(&premultiply(&pixels), nw, nh))
    } else {
        resize_bicubic(&pixels, nw, nh)
    };
    let cropped = center_crop(&resized, resolution, resolution)?;
    Ok(normalize(&cropped))
}

/// torchvision's `Resize(int)`: the shorter side becomes `size`, the longer keeps the aspect
/// ratio, truncated. Returns (width, height).
pub fn shorter_side_size(width: usize, height: usize, size: usize) -> (usize, usize) {
    let (short, long) = if width <= height { (width, height) } else { (height, width) };
    let new_long = ((size as f64 * long as f64) / short as f64) as usize;
    if width <= height { (size, new_long) } else { (new_long, size) }
}

/// torchvision's `CenterCrop` (offsets rounded half to even, as Python's `round`). The crop must
/// fit inside the image.
pub fn center_crop(img: &Pixels, width: usize, height: usize) -> Result<Pixels> {
    if width > img.width || height > img.height {
        return Err(Error::shape(
            OP,
            format!("crop {width}x{height} is larger than the image {}x{}", img.width, img.height),
        ));
    }
    let top = ((img.height - height) as f64 / 2.0).round_ties_even() as usize;
    let left = ((img.width - width) as f64 / 2.0).round_ties_even() as usize;
    let c = img.channels;
    let mut data = Vec::with_capacity(width * height * c);
    for y in top..top + height {
        let row = (y * img.width + left) * c;
        data.extend_from_slice(&img.data[row..row + width * c]);
    }
    Ok(Pixels { width, height, channels: c, data })
}

/// RGB (or gray, replicated) bytes to f32 [3, H, W]: `(v / 255 - mean) / std` per channel.
pub fn normalize(img: &Pixels) -> Vec<f32> {
    let plane = img.width * img.height;
    let mut out = vec![0.0f32; 3 * plane];
    for ch in 0..3 {
        // Gray (and gray + alpha) images have one colour channel.
        let src = if img.channels < 3 { 0 } else { ch };
        for i in 0..plane {
            let v = img.data[i * img.channels + src] as f32 / 255.0;
            out[ch * plane + i] = (v - CLIP_MEAN[ch]) / CLIP_STD[ch];
        }
    }
    out
}

/// PIL's "RGBA" -> "RGBa" (and "LA" -> "La"): colour times alpha / 255, rounded as Pillow does.
fn premultiply(img: &Pixels) -> Pixels {
    let c = img.channels;
    let mut data = img.data.clone();
    for px in data.chunks_exact_mut(c) {
        let a = px[c - 1] as u32;
        for v in &mut px[..c - 1] {
            let t = *v as u32 * a + 128;
            *v = (((t >> 8) + t) >> 8) as u8;
        }
    }
    Pixels { data, ..*img }
}

/// PIL's "RGBa" -> "RGBA": colour * 255 / alpha, truncated and clipped.
fn unpremultiply(img: &Pixels) -> Pixels {
    let c = img.channels;
    let mut data = img.data.clone();
    for px in data.chunks_exact_mut(c) {
        let a = px[c - 1] as u32;
        if a != 0 && a != 255 {
            for v in &mut px[..c - 1] {
                *v = (255 * *v as u32 / a).min(255) as u8;
            }
        }
    }
    Pixels { data, ..*img }
}

const PRECISION_BITS: u32 = 32 - 8 - 2;

fn bicubic(x: f64) -> f64 {
    const A: f64 = -0.5;
    let x = x.abs();
    if x < 1.0 {
        ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0
    } else if x < 2.0 {
        (((x - 5.0) * x + 8.0) * x - 4.0) * A
    } else {
        0.0
    }
}

/// Pillow's `precompute_coeffs` then `normalize_coeffs_8bpc`: for each output position the first
/// input index, the count, and fixed-point weights (`ksize` per position).
fn coefficients(in_size: usize, out_size: usize) -> (Vec<(usize, usize)>, Vec<i32>, usize) {
    let scale = in_size as f64 / out_size as f64;
    let filterscale = scale.max(1.0);
    let support = 2.0 * filterscale;
    let ksize = support.ceil() as usize * 2 + 1;
    let mut bounds = Vec::with_capacity(out_size);
    let mut kk = vec![0i32; out_size * ksize];
    let mut k = vec![0f64; ksize];
    for xx in 0..out_size {
        let center = (xx as f64 + 0.5) * scale;
        let ss = 1.0 / filterscale;
        // C's (int) cast truncates toward zero.
        let xmin = ((center - support + 0.5) as i64).max(0) as usize;
        let xmax = ((center + support + 0.5) as i64).min(in_size as i64) as usize - xmin;
        let mut ww = 0.0;
        for (x, kx) in k.iter_mut().enumerate().take(xmax) {
            let w = bicubic((x as f64 + xmin as f64 - center + 0.5) * ss);
            *kx = w;
            ww += w;
        }
        for (x, kx) in k.iter().enumerate().take(xmax) {
            let v = if ww != 0.0 { kx / ww } else { *kx };
            let f = v * (1u32 << PRECISION_BITS) as f64;
            kk[xx * ksize + x] = if v < 0.0 { (-0.5 + f) as i32 } else { (0.5 + f) as i32 };
        }
        bounds.push((xmin, xmax));
    }
    (bounds, kk, ksize)
}

fn clip8(v: i64) -> u8 {
    if v >= (1i64 << PRECISION_BITS << 8) {
        255
    } else if v <= 0 {
        0
    } else {
        (v >> PRECISION_BITS) as u8
    }
}

/// Pillow's bicubic `resize` on an 8-bit image (no box, no reducing gap).
pub fn resize_bicubic(img: &Pixels, width: usize, height: usize) -> Pixels {
    let c = img.channels;
    let mut cur = img.clone();
    if width != img.width {
        let (bounds, kk, ksize) = coefficients(img.width, width);
        let mut data = vec![0u8; width * cur.height * c];
        for y in 0..cur.height {
            let row = &cur.data[y * cur.width * c..(y + 1) * cur.width * c];
            for (xx, &(xmin, n)) in bounds.iter().enumerate() {
                let k = &kk[xx * ksize..xx * ksize + n];
                for ch in 0..c {
                    let mut ss = 1i64 << (PRECISION_BITS - 1);
                    for (x, &kx) in k.iter().enumerate() {
                        ss += row[(xmin + x) * c + ch] as i64 * kx as i64;
                    }
                    data[(y * width + xx) * c + ch] = clip8(ss);
                }
            }
        }
        cur = Pixels { width, height: cur.height, channels: c, data };
    }
    if height != img.height {
        let (bounds, kk, ksize) = coefficients(img.height, height);
        let w = cur.width;
        let mut data = vec![0u8; w * height * c];
        for (yy, &(ymin, n)) in bounds.iter().enumerate() {
            let k = &kk[yy * ksize..yy * ksize + n];
            for i in 0..w * c {
                let mut ss = 1i64 << (PRECISION_BITS - 1);
                for (y, &ky) in k.iter().enumerate() {
                    ss += cur.data[(ymin + y) * w * c + i] as i64 * ky as i64;
                }
                data[yy * w * c + i] = clip8(ss);
            }
        }
        cur = Pixels { width: w, height, channels: c, data };
    }
    cur
}

/// Pixel values [N, 3, H, W] by the official DecisionNCE package's rule for tensors given to
/// `encode_image`: when the largest value of the whole batch is above 10 every value is divided
/// by 255; each image is resized as `T.Resize(R, interpolation=BICUBIC, antialias=None)` resizes a
/// float tensor (the shorter side becomes R, the longer keeps the aspect ratio truncated; PyTorch's
/// bicubic interpolation with a = -0.75, half-pixel centres, edge samples repeated, no
/// antialiasing and no clamping; an image already of that size is left as it is), centre-cropped
/// to R x R and normalised with CLIP's mean and std. Returns f32 [N, 3, R, R].
pub fn preprocess_array(values: &[f32], n: usize, h: usize, w: usize, resolution: usize) -> Result<Vec<f32>> {
    if resolution == 0 {
        return Err(Error::invalid(OP, "resolution must be positive"));
    }
    if n == 0 || h == 0 || w == 0 {
        return Err(Error::shape(OP, format!("needs at least one non-empty image, got [{n}, 3, {h}, {w}]")));
    }
    if values.len() != n * 3 * h * w {
        return Err(Error::shape(OP, format!("{} values cannot fill [{n}, 3, {h}, {w}]", values.len())));
    }
    if let Some(i) = values.iter().position(|v| !v.is_finite()) {
        return Err(Error::invalid(
            OP,
            format!("pixel value {} (image {}) is not finite", values[i], i / (3 * h * w)),
        ));
    }
    let max = values.iter().fold(f32::NEG_INFINITY, |m, &v| m.max(v));
    let scale = if max > 10.0 { 255.0 } else { 1.0 };
    let (nw, nh) = shorter_side_size(w, h, resolution);
    let (r, plane) = (resolution, h * w);
    let top = ((nh - r) as f64 / 2.0).round_ties_even() as usize;
    let left = ((nw - r) as f64 / 2.0).round_ties_even() as usize;
    let rows = CubicTaps::new(h, nh);
    let cols = CubicTaps::new(w, nw);
    let mut out = vec![0.0f32; n * 3 * r * r];
    for (img, dst) in values.chunks(3 * plane).zip(out.chunks_mut(3 * r * r)) {
        for ch in 0..3 {
            let src: Vec<f32> = img[ch * plane..(ch + 1) * plane].iter().map(|v| v / scale).collect();
            for y in 0..r {
                for x in 0..r {
                    let v = if (nw, nh) == (w, h) {
                        src[(top + y) * w + left + x]
                    } else {
                        let (iy, wy) = rows.at(top + y);
                        let (ix, wx) = cols.at(left + x);
                        let row = |yy: usize| (0..4).fold(0.0f32, |a, k| a + wx[k] * src[yy * w + ix[k]]);
                        (0..4).fold(0.0f32, |a, k| a + wy[k] * row(iy[k]))
                    };
                    dst[(ch * r + y) * r + x] = (v - CLIP_MEAN[ch]) / CLIP_STD[ch];
                }
            }
        }
    }
    Ok(out)
}

/// PyTorch's bicubic taps for one axis (`upsample_bicubic2d`, `align_corners=False`): for each
/// output position the four clamped input indices and their weights.
struct CubicTaps {
    index: Vec<[usize; 4]>,
    weight: Vec<[f32; 4]>,
}

impl CubicTaps {
    fn new(in_size: usize, out_size: usize) -> Self {
        const A: f32 = -0.75;
        let near = |x: f32| ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0;
        let far = |x: f32| ((A * x - 5.0 * A) * x + 8.0 * A) * x - 4.0 * A;
        let scale = in_size as f32 / out_size as f32;
        let last = in_size as i64 - 1;
        let (mut index, mut weight) = (Vec::with_capacity(out_size), Vec::with_capacity(out_size));
        for o in 0..out_size {
            let real = scale * (o as f32 + 0.5) - 0.5;
            let floor = real.floor();
            let t = real - floor;
            let i = floor as i64;
            index.push([0, 1, 2, 3].map(|k| (i - 1 + k).clamp(0, last) as usize));
            weight.push([far(t + 1.0), near(t), near(1.0 - t), far(2.0 - t)]);
        }
        Self { index, weight }
    }

    fn at(&self, o: usize) -> ([usize; 4], [f32; 4]) {
        (self.index[o], self.weight[o])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sizes_and_crop() {
        assert_eq!(shorter_side_size(37, 23, 64), (102, 64));
        assert_eq!(shorter_side_size(23, 37, 16), (16, 25));
        assert_eq!(shorter_side_size(10, 10, 7), (7, 7));
        let img = Pixels::new(5, 1, 1, vec![0, 1, 2, 3, 4]).unwrap();
        // (5 - 2) / 2 = 1.5 rounds to 2; (5 - 4) / 2 = 0.5 rounds to 0.
        assert_eq!(center_crop(&img, 2, 1).unwrap().data, vec![2, 3]);
        assert_eq!(center_crop(&img, 4, 1).unwrap().data, vec![0, 1, 2, 3]);
        assert!(center_crop(&img, 6, 1).is_err());
    }

    #[test]
    fn array_rule_scales_keeps_constants_and_crops() {
        // One constant 255 image and one of 0: the batch's max is above 10, so both are divided.
        let (h, w) = (5, 9);
        let mut v = vec![255.0f32; 3 * h * w];
        v.extend(vec![0.0f32; 3 * h * w]);
        let out = preprocess_array(&v, 2, h, w, 4).unwrap();
        assert_eq!(out.len(), 2 * 3 * 16);
        for ch in 0..3 {
            let want = [(1.0 - CLIP_MEAN[ch]) / CLIP_STD[ch], -CLIP_MEAN[ch] / CLIP_STD[ch]];
            for (img, want) in want.iter().enumerate() {
                let plane = &out[(img * 3 + ch) * 16..(img * 3 + ch + 1) * 16];
                assert!(plane.iter().all(|x| (x - want).abs() < 1e-5), "{plane:?} vs {want}");
            }
        }
        // At the model's size the values are only normalised (max <= 10: not divided).
        let v: Vec<f32> = (0..3 * 16).map(|i| i as f32 / 48.0).collect();
        let out = preprocess_array(&v, 1, 4, 4, 4).unwrap();
        for (i, (o, x)) in out.iter().zip(&v).enumerate() {
            let ch = i / 16;
            assert_eq!(*o, (x - CLIP_MEAN[ch]) / CLIP_STD[ch]);
        }
        assert!(preprocess_array(&v, 1, 4, 4, 0).is_err());
        assert!(preprocess_array(&v[1..], 1, 4, 4, 4).is_err());
        assert!(preprocess_array(&[f32::NAN; 48], 1, 4, 4, 4).is_err());
    }

    #[test]
    fn constant_images_stay_constant() {
        let img = Pixels::new(9, 4, 3, vec![77; 9 * 4 * 3]).unwrap();
        for (w, h) in [(3, 2), (20, 11), (9, 1)] {
            let r = resize_bicubic(&img, w, h);
            assert_eq!((r.width, r.height), (w, h));
            assert!(r.data.iter().all(|&v| v == 77));
        }
    }
}
