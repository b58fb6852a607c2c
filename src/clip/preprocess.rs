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
    fn constant_images_stay_constant() {
        let img = Pixels::new(9, 4, 3, vec![77; 9 * 4 * 3]).unwrap();
        for (w, h) in [(3, 2), (20, 11), (9, 1)] {
            let r = resize_bicubic(&img, w, h);
            assert_eq!((r.width, r.height), (w, h));
            assert!(r.data.iter().all(|&v| v == 77));
        }
    }
}
