//! Trajectory-consistent augmentation: one RandomResizedCrop for all frames of a segment (so the
//! change from start to goal is not confused with a change of crop), brightness jitter drawn per
//! frame, CLIP normalisation, planar f32 output.
//!
//! The official pipeline applies `ColorJitter(0.5)` to each frame, then one
//! `RandomResizedCrop(224, scale=(0.2, 1.0))` to the stacked frames. Here both happen in one pass:
//! brightness scales each source pixel and clips it to [0, 1] before it is filtered, as it would
//! be on the full frame, and only the pixels under the crop are touched.

use image::RgbImage;
use rand::Rng;

/// CLIP's per-channel mean and standard deviation (RGB, on [0, 1] pixels), digits as published.
#[allow(clippy::excessive_precision)]
pub const CLIP_MEAN: [f32; 3] = [0.481_454_66, 0.457_827_5, 0.408_210_73];
#[allow(clippy::excessive_precision)]
pub const CLIP_STD: [f32; 3] = [0.268_629_54, 0.261_302_58, 0.275_777_11];

/// The largest output side accepted: well past any CLIP input (224 to 448), small enough that a
/// frame's buffer cannot exhaust host memory.
pub const MAX_RESOLUTION: usize = 4096;

/// A crop in source pixels: columns `x..x + w`, rows `y..y + h`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub struct CropBox {
    pub x: u32,
    pub y: u32,
    pub w: u32,
    pub h: u32,
}

impl CropBox {
    pub fn full(width: u32, height: u32) -> CropBox {
        CropBox { x: 0, y: 0, w: width, h: height }
    }

    /// The same crop on a frame of another size (replacement frames normally share the size).
    pub fn rescaled(self, from: (u32, u32), to: (u32, u32)) -> CropBox {
        if from == to {
            return self;
        }
        let sx = to.0 as f64 / from.0 as f64;
        let sy = to.1 as f64 / from.1 as f64;
        let x = ((self.x as f64 * sx).round() as u32).min(to.0 - 1);
        let y = ((self.y as f64 * sy).round() as u32).min(to.1 - 1);
        let w = ((self.w as f64 * sx).round() as u32).clamp(1, to.0 - x);
        let h = ((self.h as f64 * sy).round() as u32).clamp(1, to.1 - y);
        CropBox { x, y, w, h }
    }
}

/// torchvision's `RandomResizedCrop.get_params`: up to ten tries at an area fraction uniform in
/// `scale` and an aspect ratio log-uniform in `ratio`, then a centred crop of the nearest allowed
/// aspect ratio.
pub fn random_resized_crop(
    width: u32,
    height: u32,
    scale: (f64, f64),
    ratio: (f64, f64),
    rng: &mut impl Rng,
) -> CropBox {
    let area = width as f64 * height as f64;
    let (lr0, lr1) = (ratio.0.ln(), ratio.1.ln());
    for _ in 0..10 {
        let target = area * uniform(rng, scale.0, scale.1);
        let aspect = uniform(rng, lr0, lr1).exp();
        let w = (target * aspect).sqrt().round() as i64;
        let h = (target / aspect).sqrt().round() as i64;
        if 0 < w && w <= width as i64 && 0 < h && h <= height as i64 {
            let y = rng.random_range(0..=(height as i64 - h)) as u32;
            let x = rng.random_range(0..=(width as i64 - w)) as u32;
            return CropBox { x, y, w: w as u32, h: h as u32 };
        }
    }
    let in_ratio = width as f64 / height as f64;
    let (min_r, max_r) = (ratio.0.min(ratio.1), ratio.0.max(ratio.1));
    let (w, h) = if in_ratio < min_r {
        (width, ((width as f64 / min_r).round() as u32).clamp(1, height))
    } else if in_ratio > max_r {
        (((height as f64 * max_r).round() as u32).clamp(1, width), height)
    } else {
        (width, height)
    };
    CropBox { x: (width - w) / 2, y: (height - h) / 2, w, h }
}

fn uniform(rng: &mut impl Rng, lo: f64, hi: f64) -> f64 {
    if hi <= lo { lo } else { lo + (hi - lo) * rng.random::<f64>() }
}

/// The augmentation drawn for one segment.
#[derive(Clone, Debug, PartialEq)]
pub struct SegmentAugment {
    /// Shared by every frame (in the first frame's pixels).
    pub crop: CropBox,
    /// One brightness factor per frame.
    pub brightness: Vec<f32>,
}

/// The augmentation settings (defaults: the official training's).
#[derive(Clone, Debug, PartialEq)]
pub struct Augment {
    /// Output side in pixels (square).
    pub resolution: usize,
    /// RandomResizedCrop area fraction range.
    pub scale: (f64, f64),
    /// RandomResizedCrop aspect ratio range.
    pub ratio: (f64, f64),
    /// ColorJitter brightness: factors uniform in [max(0, 1 - b), 1 + b]; 0 turns it off.
    pub brightness: f32,
    /// False: no crop and no jitter, the whole frame resized (for looking at data, evaluation).
    pub random: bool,
}

impl Default for Augment {
    fn default() -> Self {
        Augment {
            resolution: 224,
            scale: (0.2, 1.0),
            ratio: (3.0 / 4.0, 4.0 / 3.0),
            brightness: 0.5,
            random: true,
        }
    }
}

impl Augment {
    pub fn with_resolution(resolution: usize) -> Self {
        Augment { resolution, ..Augment::default() }
    }

    /// Checks the ranges (crop area fraction in (0, 1], aspect ratios positive, brightness in
    /// [0, 1], resolution 1 to [`MAX_RESOLUTION`]).
    pub fn validate(&self) -> crate::error::Result<()> {
        let op = "augmentation";
        let (s0, s1) = self.scale;
        if !(s0 > 0.0 && s0 <= s1 && s1 <= 1.0) {
            return Err(crate::error::Error::invalid(
                op,
                format!("the crop scale range must satisfy 0 < min <= max <= 1, got {s0}..{s1}"),
            ));
        }
        let (r0, r1) = self.ratio;
        if !(r0 > 0.0 && r0 <= r1 && r1.is_finite()) {
            return Err(crate::error::Error::invalid(
                op,
                format!("the aspect ratio range must satisfy 0 < min <= max, got {r0}..{r1}"),
            ));
        }
        if !(0.0..=1.0).contains(&self.brightness) {
            // Past 1 the lower factor max(0, 1 - b) is 0: some frames would be black.
            return Err(crate::error::Error::invalid(
                op,
                format!("the brightness jitter must be in [0, 1], got {}", self.brightness),
            ));
        }
        if !(1..=MAX_RESOLUTION).contains(&self.resolution) {
            return Err(crate::error::Error::invalid(
                op,
                format!("the resolution must be 1 to {MAX_RESOLUTION} pixels, got {}", self.resolution),
            ));
        }
        Ok(())
    }

    /// Floats per frame in the output: 3 * resolution^2.
    pub fn frame_len(&self) -> usize {
        3 * self.resolution * self.resolution
    }

    /// Draws the crop (for a first frame of `width` x `height`) and `frames` brightness factors.
    pub fn draw(&self, width: u32, height: u32, frames: usize, rng: &mut impl Rng) -> SegmentAugment {
        if !self.random {
            return SegmentAugment { crop: CropBox::full(width, height), brightness: vec![1.0; frames] };
        }
        let crop = random_resized_crop(width, height, self.scale, self.ratio, rng);
        let b = self.brightness as f64;
        let brightness = (0..frames)
            .map(|_| if b > 0.0 { uniform(rng, (1.0 - b).max(0.0), 1.0 + b) as f32 } else { 1.0 })
            .collect();
        SegmentAugment { crop, brightness }
    }

    /// Writes the frames of a segment, each as normalised planar RGB, into `out`
    /// (`frames.len() * frame_len()` floats: [F, 3, H, W]).
    pub fn apply(&self, frames: &[&RgbImage], params: &SegmentAugment, out: &mut [f32]) {
        let n = self.frame_len();
        assert_eq!(out.len(), frames.len() * n, "augment output length");
        let first = frames.first().map(|f| f.dimensions()).unwrap_or((1, 1));
        for (k, frame) in frames.iter().enumerate() {
            let crop = params.crop.rescaled(first, frame.dimensions());
            let b = params.brightness.get(k).copied().unwrap_or(1.0);
            resize_crop_normalize(frame, crop, b, self.resolution, &mut out[k * n..(k + 1) * n]);
        }
    }
}

/// Filter taps: for each output coordinate the first source index (relative to the crop), the
/// number of taps and their normalised weights (`width` slots each).
struct Taps {
    start: Vec<usize>,
    len: Vec<usize>,
    weights: Vec<f32>,
    width: usize,
}

/// Triangle-filter taps mapping `len` source pixels onto `out` pixels, widened by the downscale
/// factor (antialiased bilinear, as PIL and torchvision's `antialias=True` do).
fn taps(len: u32, out: usize) -> Taps {
    let scale = len as f64 / out as f64;
    let filter_scale = scale.max(1.0);
    let support = filter_scale;
    let width = (support.ceil() as usize) * 2 + 1;
    let mut t = Taps {
        start: Vec::with_capacity(out),
        len: Vec::with_capacity(out),
        weights: vec![0.0; out * width],
        width,
    };
    for i in 0..out {
        let center = (i as f64 + 0.5) * scale;
        let lo = ((center - support + 0.5).floor().max(0.0)) as i64;
        let hi = ((center + support + 0.5).floor() as i64).min(len as i64).max(lo + 1);
        let n = ((hi - lo) as usize).min(width);
        let w = &mut t.weights[i * width..i * width + n];
        let mut total = 0.0;
        for (k, v) in w.iter_mut().enumerate() {
            let x = (((lo + k as i64) as f64 - center + 0.5) / filter_scale).abs();
            let f = (1.0 - x).max(0.0);
            *v = f as f32;
            total += f;
        }
        if total > 0.0 {
            w.iter_mut().for_each(|v| *v = (*v as f64 / total) as f32);
        } else {
            w.iter_mut().for_each(|v| *v = 1.0 / n as f32);
        }
        t.start.push(lo as usize);
        t.len.push(n);
    }
    t
}

/// Crops `crop` out of `src`, scales brightness by `brightness` (clipped to [0, 1]), resizes to
/// `res` x `res` and writes CLIP-normalised planar RGB (3 * res * res floats) to `out`.
pub fn resize_crop_normalize(src: &RgbImage, crop: CropBox, brightness: f32, res: usize, out: &mut [f32]) {
    let (sw, sh) = src.dimensions();
    let (cx, cy) = (crop.x.min(sw - 1), crop.y.min(sh - 1));
    let crop = CropBox { x: cx, y: cy, w: crop.w.clamp(1, sw - cx), h: crop.h.clamp(1, sh - cy) };
    let plane = res * res;
    assert!(out.len() >= 3 * plane, "output holds 3 x {res} x {res} floats");
    let lut: Vec<f32> = (0..256).map(|v| (v as f32 / 255.0 * brightness).min(1.0)).collect();
    let hx = taps(crop.w, res);
    let vy = taps(crop.h, res);
    let raw = src.as_raw();
    let stride = sw as usize * 3;
    let (cw, rows) = (crop.w as usize, crop.h as usize);
    // Horizontal pass over the rows under the crop, into planes [3][rows][res].
    let mut tmp = vec![0.0f32; 3 * rows * res];
    let mut line = vec![0.0f32; cw * 3];
    for r in 0..rows {
        let off = (crop.y as usize + r) * stride + crop.x as usize * 3;
        for (d, &v) in line.iter_mut().zip(&raw[off..off + cw * 3]) {
            *d = lut[v as usize];
        }
        for i in 0..res {
            let (s, n) = (hx.start[i], hx.len[i]);
            let w = &hx.weights[i * hx.width..i * hx.width + n];
            let px = &line[s * 3..(s + n) * 3];
            let (mut a, mut b, mut c) = (0.0f32, 0.0f32, 0.0f32);
            for (wk, p) in w.iter().zip(px.chunks_exact(3)) {
                a += wk * p[0];
                b += wk * p[1];
                c += wk * p[2];
            }
            tmp[r * res + i] = a;
            tmp[(rows + r) * res + i] = b;
            tmp[(2 * rows + r) * res + i] = c;
        }
    }
    // Vertical pass straight into the normalised output planes (contiguous rows: vectorises).
    for ch in 0..3 {
        let (mean, inv_std) = (CLIP_MEAN[ch], 1.0 / CLIP_STD[ch]);
        let src_plane = &tmp[ch * rows * res..(ch + 1) * rows * res];
        for o in 0..res {
            let (s, n) = (vy.start[o], vy.len[o]);
            let w = &vy.weights[o * vy.width..o * vy.width + n];
            let dst = &mut out[ch * plane + o * res..ch * plane + (o + 1) * res];
            dst.fill(0.0);
            for (k, &wk) in w.iter().enumerate() {
                let row = &src_plane[(s + k) * res..(s + k + 1) * res];
                for (d, &v) in dst.iter_mut().zip(row) {
                    *d += wk * v;
                }
            }
            for d in dst.iter_mut() {
                *d = (*d - mean) * inv_std;
            }
        }
    }
}

/// A normalised planar frame (3 * res * res floats) back to viewable 8-bit RGB.
pub fn denormalize(chw: &[f32], res: usize) -> RgbImage {
    let plane = res * res;
    let mut img = RgbImage::new(res as u32, res as u32);
    for (idx, px) in img.pixels_mut().enumerate() {
        for ch in 0..3 {
            let v = chw[ch * plane + idx] * CLIP_STD[ch] + CLIP_MEAN[ch];
            px.0[ch] = (v.clamp(0.0, 1.0) * 255.0).round() as u8;
        }
    }
    img
}

/// The frames of one segment ([F, 3, res, res] floats) side by side, with a thin gap.
pub fn contact_sheet(segment: &[f32], frames: usize, res: usize) -> RgbImage {
    let gap = 4u32;
    let r = res as u32;
    let width = frames as u32 * r + gap * frames.saturating_sub(1) as u32;
    let mut sheet = RgbImage::from_pixel(width.max(1), r, image::Rgb([255, 255, 255]));
    let n = 3 * res * res;
    for k in 0..frames {
        let img = denormalize(&segment[k * n..(k + 1) * n], res);
        image::imageops::replace(&mut sheet, &img, (k as u32 * (r + gap)) as i64, 0);
    }
    sheet
}
