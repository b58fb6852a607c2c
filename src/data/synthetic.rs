//! The built-in video-language dataset: short procedurally rendered videos of simple table-top
//! scenes, each narrated by an instruction from a small grammar.
//!
//! Videos come in mirrored pairs (video 2k and 2k+1) that share the scene: background, target
//! object, timing and camera path. One pair member does the opposite of the other:
//! - same start, opposite motion: `move the red block left` / `... right`, `push the red block away`
//!   / `pull the red block closer`;
//! - the same video played backwards: `open the blue box` / `close the blue box`, `turn on the green
//!   lamp` / `turn off the green lamp`, `lift the yellow ball` / `put down the yellow ball`.
//!
//! Each member gets its own distractor objects (kept clear of the target's path). So single frames
//! of a pair look alike, up to the distractors, and only the change from start to goal tells the two
//! instructions apart, which is what DecisionNCE has to learn. Camera jitter moves the whole scene
//! by a pixel or two from frame to frame.

use super::annotations::{Annotation, timestamp, write_annotations};
use super::frames::frame_path;
use super::{Dataset, FrameError, FrameSource};
use crate::error::{Error, Result};
use image::RgbImage;
use rand::rngs::StdRng;
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// How many videos, how long, how large.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct SynthConfig {
    pub videos: usize,
    /// Frames per video (2 to 256).
    pub frames: usize,
    /// Width and height in pixels (16 to 512).
    pub size: u32,
    pub seed: u64,
}

impl Default for SynthConfig {
    fn default() -> Self {
        SynthConfig { videos: 240, frames: 16, size: 64, seed: 0 }
    }
}

/// The colours a target object can have, named in its instruction.
pub const COLOURS: [(&str, [u8; 3]); 6] = [
    ("red", [210, 40, 40]),
    ("green", [40, 160, 60]),
    ("blue", [40, 80, 210]),
    ("yellow", [230, 200, 40]),
    ("purple", [140, 60, 180]),
    ("orange", [240, 130, 30]),
];

const DISTRACTOR_COLOURS: [[u8; 3]; 6] =
    [[128, 128, 128], [70, 70, 70], [130, 90, 55], [235, 160, 190], [30, 120, 120], [235, 235, 230]];
const TABLES: [[u8; 3]; 4] = [[170, 130, 90], [190, 160, 120], [150, 110, 80], [180, 180, 175]];
const WALLS: [[u8; 3]; 3] = [[200, 205, 210], [220, 215, 200], [170, 185, 200]];
const HORIZON: f32 = 0.3;

/// Whether instruction `b` is the mirror of instruction `a` in the synthetic grammar (same
/// objects, opposite direction).
pub fn is_mirror(a: &str, b: &str) -> bool {
    mirror_of(a).is_some_and(|m| m == b)
}

/// The mirrored twin of an instruction of the synthetic grammar (`None` for any other text).
pub fn mirror_of(instruction: &str) -> Option<String> {
    Task::all().into_iter().find(|t| t.instruction() == instruction).map(|t| t.mirror().instruction())
}

/// What a video shows being done.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Family {
    /// A block slides left or right.
    Move,
    /// A block slides away from the camera (smaller, higher) or towards it.
    PushPull,
    /// A box's lid opens or closes.
    Box,
    /// A lamp's bulb lights up (and the room with it) or goes dark.
    Lamp,
    /// A ball rises off the table or comes down onto it.
    Lift,
}

pub const FAMILIES: [Family; 5] = [Family::Move, Family::PushPull, Family::Box, Family::Lamp, Family::Lift];

/// One instruction of the grammar: a family, a colour and which of the mirrored pair.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct Task {
    pub family: Family,
    pub colour: usize,
    /// left, push, open, turn on, lift (true); right, pull, close, turn off, put down (false).
    pub first: bool,
}

impl Task {
    pub fn mirror(self) -> Task {
        Task { first: !self.first, ..self }
    }

    /// Whether the mirrored task is this one played backwards (else: same start, opposite motion).
    pub fn mirror_is_reversal(self) -> bool {
        matches!(self.family, Family::Box | Family::Lamp | Family::Lift)
    }

    pub fn instruction(self) -> String {
        let c = COLOURS[self.colour].0;
        match (self.family, self.first) {
            (Family::Move, true) => format!("move the {c} block left"),
            (Family::Move, false) => format!("move the {c} block right"),
            (Family::PushPull, true) => format!("push the {c} block away"),
            (Family::PushPull, false) => format!("pull the {c} block closer"),
            (Family::Box, true) => format!("open the {c} box"),
            (Family::Box, false) => format!("close the {c} box"),
            (Family::Lamp, true) => format!("turn on the {c} lamp"),
            (Family::Lamp, false) => format!("turn off the {c} lamp"),
            (Family::Lift, true) => format!("lift the {c} ball"),
            (Family::Lift, false) => format!("put down the {c} ball"),
        }
    }

    /// EPIC-style verb, verb class, noun, noun class, all nouns, all noun classes.
    fn epic_fields(self) -> [String; 6] {
        let c = COLOURS[self.colour].0;
        let (verb, vclass) = match (self.family, self.first) {
            (Family::Move, true) => ("move-left", 0),
            (Family::Move, false) => ("move-right", 1),
            (Family::PushPull, true) => ("push", 2),
            (Family::PushPull, false) => ("pull", 3),
            (Family::Box, true) => ("open", 4),
            (Family::Box, false) => ("close", 5),
            (Family::Lamp, true) => ("turn-on", 6),
            (Family::Lamp, false) => ("turn-off", 7),
            (Family::Lift, true) => ("lift", 8),
            (Family::Lift, false) => ("put-down", 9),
        };
        let (noun, part) = match self.family {
            Family::Move | Family::PushPull => ("block", None),
            Family::Box => ("box", Some(("lid", 99))),
            Family::Lamp => ("lamp", Some(("switch", 98))),
            Family::Lift => ("ball", None),
        };
        let nclass = match self.family {
            Family::Move | Family::PushPull => 0,
            Family::Box => 1,
            Family::Lamp => 2,
            Family::Lift => 3,
        } * COLOURS.len()
            + self.colour;
        let noun = format!("{noun}:{c}");
        let (all, all_classes) = match part {
            None => (format!("['{noun}']"), format!("[{nclass}]")),
            Some((p, pc)) => (format!("['{noun}', '{p}']"), format!("[{nclass}, {pc}]")),
        };
        [verb.into(), vclass.to_string(), noun, nclass.to_string(), all, all_classes]
    }

    /// Every task of the grammar, first members of pairs first.
    pub fn all() -> Vec<Task> {
        let mut v = Vec::new();
        for first in [true, false] {
            for family in FAMILIES {
                for colour in 0..COLOURS.len() {
                    v.push(Task { family, colour, first });
                }
            }
        }
        v
    }
}

/// A rectangle in pixels, inclusive-exclusive: columns `x0..x1`, rows `y0..y1`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PixelBox {
    pub x0: u32,
    pub y0: u32,
    pub x1: u32,
    pub y1: u32,
}

impl PixelBox {
    pub fn contains(&self, x: u32, y: u32) -> bool {
        x >= self.x0 && x < self.x1 && y >= self.y0 && y < self.y1
    }
}

/// One rendered video.
#[derive(Clone, Debug)]
pub struct SynthVideo {
    pub video_id: String,
    pub task: Task,
    pub instruction: String,
    pub frames: Vec<Arc<RgbImage>>,
    /// Where this video's distractors are drawn, over all frames (a margin included).
    pub distractors: Vec<PixelBox>,
}

/// A set of synthetic videos in memory.
#[derive(Clone, Debug)]
pub struct SyntheticSet {
    pub config: SynthConfig,
    pub videos: Vec<SynthVideo>,
}

#[derive(Clone, Copy, Debug)]
enum Shape {
    Rect,
    Circle,
    Triangle,
}

#[derive(Clone, Debug)]
struct Distractor {
    shape: Shape,
    colour: [f32; 3],
    x: f32,
    y: f32,
    half: f32,
    vx: f32,
    vy: f32,
}

/// What the two members of a pair share.
#[derive(Clone, Debug)]
struct Scene {
    wall: [f32; 3],
    table: [f32; 3],
    stripe_freq: f32,
    stripe_phase: f32,
    task: Task,
    x: f32,
    y: f32,
    half: f32,
    travel: f32,
    t0: f32,
    t1: f32,
    camera: Vec<(f32, f32)>,
}

fn rgb(c: [u8; 3]) -> [f32; 3] {
    [c[0] as f32 / 255.0, c[1] as f32 / 255.0, c[2] as f32 / 255.0]
}

fn smoothstep(s: f32) -> f32 {
    let s = s.clamp(0.0, 1.0);
    s * s * (3.0 - 2.0 * s)
}

impl Scene {
    fn new(task: Task, frames: usize, size: u32, rng: &mut StdRng) -> Scene {
        let half = rng.random_range(0.065..0.085);
        let (x, y, travel) = match task.family {
            Family::Move => {
                (rng.random_range(0.4..0.6), rng.random_range(0.55..0.75), rng.random_range(0.2..0.26))
            }
            Family::PushPull => (rng.random_range(0.3..0.7), rng.random_range(0.6..0.72), 0.0),
            Family::Box => (rng.random_range(0.3..0.7), rng.random_range(0.6..0.78), 0.0),
            Family::Lamp => (rng.random_range(0.3..0.7), rng.random_range(0.72..0.8), 0.0),
            Family::Lift => (rng.random_range(0.3..0.7), rng.random_range(0.7..0.82), 0.0),
        };
        // The change spans most of the video (the lamp is on a dimmer), so that nearly every
        // segment the sampler draws shows some of it.
        let (t0, t1) = (rng.random_range(0.0..0.15), rng.random_range(0.85..1.0));
        // Camera: a damped random walk of about a pixel and a half.
        let a = 1.5 / size as f32;
        let mut camera = Vec::with_capacity(frames);
        let (mut cx, mut cy) = (rng.random_range(-a..=a), rng.random_range(-a..=a));
        for _ in 0..frames {
            camera.push((cx, cy));
            cx = 0.6 * cx + rng.random_range(-a..=a);
            cy = 0.6 * cy + rng.random_range(-a..=a);
        }
        Scene {
            wall: rgb(WALLS[rng.random_range(0..WALLS.len())]),
            table: rgb(TABLES[rng.random_range(0..TABLES.len())]),
            stripe_freq: rng.random_range(25.0..60.0),
            stripe_phase: rng.random_range(0.0..std::f32::consts::TAU),
            task,
            x,
            y,
            half,
            travel,
            t0,
            t1,
            camera,
        }
    }

    /// Progress of the first pair member at frame t.
    fn progress(&self, t: usize, frames: usize) -> f32 {
        let u = if frames > 1 { t as f32 / (frames - 1) as f32 } else { 1.0 };
        smoothstep((u - self.t0) / (self.t1 - self.t0))
    }

    /// The world region the target occupies at some point of either pair member, with a margin.
    fn target_region(&self) -> (f32, f32, f32, f32) {
        let (x, y, h) = (self.x, self.y, self.half);
        let (x0, y0, x1, y1) = match self.task.family {
            Family::Move => (x - self.travel - h, y - h, x + self.travel + h, y + h * 1.5),
            Family::PushPull => (x - 1.4 * h, y - 0.2 - h, x + 1.4 * h, y + 0.15 + 1.5 * h),
            Family::Box => (x - 0.13, y - 0.17, x + 0.13, y + 0.09),
            Family::Lamp => (x - 0.2, y - 0.38, x + 0.2, y + 0.06),
            Family::Lift => (x - 0.08, y - 0.33, x + 0.08, y + 0.09),
        };
        (x0 - 0.03, y0 - 0.03, x1 + 0.03, y1 + 0.03)
    }
}

/// A float RGB canvas with shapes drawn by signed distance (antialiased edges).
struct Canvas {
    size: u32,
    px: Vec<[f32; 3]>,
    cam: (f32, f32),
}

impl Canvas {
    /// Pixel rows/columns that can touch the world box.
    fn span(&self, lo: f32, hi: f32, cam: f32) -> (u32, u32) {
        let s = self.size as f32;
        let a = (((lo + cam) * s).floor() - 1.0).max(0.0) as u32;
        let b = (((hi + cam) * s).ceil() + 1.0).clamp(0.0, s) as u32;
        (a.min(self.size), b)
    }

    /// Blends `colour` where `sdf` (world units, negative inside) covers, inside the world box.
    fn fill(
        &mut self,
        bx: (f32, f32, f32, f32),
        colour: [f32; 3],
        alpha: f32,
        sdf: impl Fn(f32, f32) -> f32,
    ) {
        let s = self.size as f32;
        let (i0, i1) = self.span(bx.0, bx.2, self.cam.0);
        let (j0, j1) = self.span(bx.1, bx.3, self.cam.1);
        for j in j0..j1 {
            for i in i0..i1 {
                let wx = (i as f32 + 0.5) / s - self.cam.0;
                let wy = (j as f32 + 0.5) / s - self.cam.1;
                let cov = (0.5 - sdf(wx, wy) * s).clamp(0.0, 1.0) * alpha;
                if cov > 0.0 {
                    let p = &mut self.px[(j * self.size + i) as usize];
                    for c in 0..3 {
                        p[c] += (colour[c] - p[c]) * cov;
                    }
                }
            }
        }
    }

    fn rect(&mut self, cx: f32, cy: f32, hw: f32, hh: f32, colour: [f32; 3], alpha: f32) {
        self.fill((cx - hw, cy - hh, cx + hw, cy + hh), colour, alpha, |x, y| {
            sd_rect(x - cx, y - cy, hw, hh)
        });
    }

    fn ellipse(&mut self, cx: f32, cy: f32, rx: f32, ry: f32, colour: [f32; 3], alpha: f32) {
        let m = rx.min(ry);
        self.fill((cx - rx, cy - ry, cx + rx, cy + ry), colour, alpha, |x, y| {
            (((x - cx) / rx).powi(2) + ((y - cy) / ry).powi(2)).sqrt().mul_add(m, -m)
        });
    }

    /// An upward triangle with apex `half` above the centre and base `half` below.
    fn triangle(&mut self, cx: f32, cy: f32, half: f32, colour: [f32; 3], alpha: f32) {
        self.fill((cx - half, cy - half, cx + half, cy + half), colour, alpha, |x, y| {
            let (dx, dy) = ((x - cx).abs(), y - cy);
            // Edges: base y = half; slanted sides through the apex (0, -half) and (half, half).
            let n = (2.0f32).hypot(1.0);
            let side = (2.0 * dx - dy - half) / n;
            side.max(dy - half)
        });
    }

    /// Adds light falling off with distance from (cx, cy).
    fn glow(&mut self, cx: f32, cy: f32, radius: f32, colour: [f32; 3], strength: f32) {
        let s = self.size as f32;
        let (i0, i1) = self.span(cx - 2.0 * radius, cx + 2.0 * radius, self.cam.0);
        let (j0, j1) = self.span(cy - 2.0 * radius, cy + 2.0 * radius, self.cam.1);
        for j in j0..j1 {
            for i in i0..i1 {
                let wx = (i as f32 + 0.5) / s - self.cam.0;
                let wy = (j as f32 + 0.5) / s - self.cam.1;
                let d2 = ((wx - cx).powi(2) + (wy - cy).powi(2)) / (radius * radius);
                let g = strength * (-d2).exp();
                let p = &mut self.px[(j * self.size + i) as usize];
                for c in 0..3 {
                    p[c] += colour[c] * g;
                }
            }
        }
    }

    fn to_image(&self, light: f32) -> RgbImage {
        let mut img = RgbImage::new(self.size, self.size);
        for (dst, p) in img.pixels_mut().zip(&self.px) {
            for (d, v) in dst.0.iter_mut().zip(p) {
                *d = ((v * light).clamp(0.0, 1.0) * 255.0).round() as u8;
            }
        }
        img
    }
}

fn sd_rect(x: f32, y: f32, hw: f32, hh: f32) -> f32 {
    let dx = x.abs() - hw;
    let dy = y.abs() - hh;
    let outside = dx.max(0.0).hypot(dy.max(0.0));
    outside + dx.max(dy).min(0.0)
}

fn shade(c: [f32; 3], f: f32) -> [f32; 3] {
    [c[0] * f, c[1] * f, c[2] * f]
}

/// Renders one frame: `p` is the task's progress in the first member's sense (0 start, 1 done),
/// `dir` +1 for the first member of a same-start pair and -1 for its mirror.
fn render_frame(
    scene: &Scene,
    p: f32,
    dir: f32,
    cam: (f32, f32),
    distractors: &[Distractor],
    u: f32,
    size: u32,
) -> RgbImage {
    let s = size as f32;
    let mut cv = Canvas { size, px: vec![[0.0; 3]; (size * size) as usize], cam };
    // Wall and textured table, with an antialiased horizon.
    for j in 0..size {
        for i in 0..size {
            let wx = (i as f32 + 0.5) / s - cam.0;
            let wy = (j as f32 + 0.5) / s - cam.1;
            let t = ((wy - HORIZON) * s + 0.5).clamp(0.0, 1.0);
            let grain = 1.0 + 0.05 * (scene.stripe_freq * (wx + 0.25 * wy) + scene.stripe_phase).sin();
            let depth = 0.85 + 0.25 * ((wy - HORIZON) / (1.0 - HORIZON)).clamp(0.0, 1.0);
            let wall = shade(scene.wall, 0.9 + 0.1 * wy / HORIZON);
            let table = shade(scene.table, grain * depth);
            cv.px[(j * size + i) as usize] = [
                wall[0] + (table[0] - wall[0]) * t,
                wall[1] + (table[1] - wall[1]) * t,
                wall[2] + (table[2] - wall[2]) * t,
            ];
        }
    }
    for d in distractors {
        let (x, y) = (d.x + d.vx * u, d.y + d.vy * u);
        cv.ellipse(x + 0.01, y + d.half * 0.9, d.half * 1.1, d.half * 0.35, [0.0; 3], 0.25);
        match d.shape {
            Shape::Rect => cv.rect(x, y, d.half, d.half * 0.8, d.colour, 1.0),
            Shape::Circle => cv.ellipse(x, y, d.half, d.half, d.colour, 1.0),
            Shape::Triangle => cv.triangle(x, y, d.half, d.colour, 1.0),
        }
    }
    let colour = rgb(COLOURS[scene.task.colour].1);
    let (x, y, h) = (scene.x, scene.y, scene.half);
    let mut light = 1.0;
    match scene.task.family {
        Family::Move => {
            let cx = x - dir * scene.travel * p;
            cv.ellipse(cx + 0.01, y + h * 0.95, h * 1.2, h * 0.35, [0.0; 3], 0.3);
            cv.rect(cx, y, h, h, shade(colour, 0.7), 1.0);
            cv.rect(cx, y - h * 0.1, h * 0.85, h * 0.8, colour, 1.0);
        }
        Family::PushPull => {
            // Away: higher and smaller; closer: lower and larger.
            let (cy, k) =
                if dir > 0.0 { (y - 0.2 * p, 1.0 - 0.35 * p) } else { (y + 0.15 * p, 1.0 + 0.35 * p) };
            let hh = h * k;
            cv.ellipse(x + 0.01, cy + hh * 0.95, hh * 1.2, hh * 0.35, [0.0; 3], 0.3);
            cv.rect(x, cy, hh, hh, shade(colour, 0.7), 1.0);
            cv.rect(x, cy - hh * 0.1, hh * 0.85, hh * 0.8, colour, 1.0);
        }
        Family::Box => {
            let (hw, hh) = (0.12, 0.08);
            cv.ellipse(x + 0.01, y + hh, hw * 1.1, 0.025, [0.0; 3], 0.3);
            cv.rect(x, y, hw, hh, shade(colour, 0.8), 1.0);
            // The opening along the top of the box, dark inside.
            let open_h = 0.35 * 2.0 * hh;
            let top = y - hh;
            cv.rect(x, top + open_h / 2.0, hw * 0.9, open_h / 2.0, [0.12, 0.1, 0.08], 1.0);
            // The lid: flush over the opening when closed, standing up behind it when open.
            let lid_top = top - 0.5 * 2.0 * hh * p;
            let lid_bottom = top + open_h * (1.0 - p);
            let lid_h = ((lid_bottom - lid_top) / 2.0).max(0.004);
            cv.rect(x, (lid_top + lid_bottom) / 2.0, hw, lid_h, shade(colour, 1.15), 1.0);
        }
        Family::Lamp => {
            light = 0.8 + 0.2 * p;
            cv.ellipse(x, y, 0.07, 0.02, [0.2, 0.2, 0.2], 1.0);
            cv.rect(x, y - 0.12, 0.008, 0.12, [0.35, 0.35, 0.35], 1.0);
            let bulb = [0.35 + 0.65 * p, 0.35 + 0.63 * p, 0.3 + 0.5 * p];
            cv.ellipse(x, y - 0.2, 0.025, 0.025, bulb, 1.0);
            cv.rect(x, y - 0.26, 0.07, 0.045, colour, 1.0);
            cv.glow(x, y - 0.18, 0.1, [1.0, 0.95, 0.7], 0.6 * p);
        }
        Family::Lift => {
            let r = 0.06;
            let up = 0.25 * p;
            cv.ellipse(
                x + 0.005,
                y + r * 0.8,
                r * (1.1 - 0.4 * p),
                r * 0.3,
                [0.0; 3],
                0.45 * (1.0 - 0.5 * p),
            );
            cv.ellipse(x, y - up, r, r, colour, 1.0);
            cv.ellipse(x - r * 0.3, y - up - r * 0.3, r * 0.3, r * 0.3, shade(colour, 1.3), 0.5);
        }
    }
    cv.to_image(light)
}

fn overlaps(a: (f32, f32, f32, f32), b: (f32, f32, f32, f32)) -> bool {
    a.0 < b.2 && b.0 < a.2 && a.1 < b.3 && b.1 < a.3
}

/// One to three distractors on the table, clear of the target's path and of each other.
fn draw_distractors(scene: &Scene, rng: &mut StdRng) -> Vec<Distractor> {
    let target = scene.target_region();
    let count = rng.random_range(1..=3);
    let mut placed: Vec<Distractor> = Vec::new();
    let mut regions = vec![target];
    for _ in 0..count {
        for _try in 0..40 {
            let half: f32 = rng.random_range(0.035..0.06);
            let moving = rng.random_bool(0.5);
            let (vx, vy) = if moving {
                (rng.random_range(-0.06..0.06), rng.random_range(-0.03..0.03))
            } else {
                (0.0, 0.0)
            };
            let x: f32 = rng.random_range(0.08..0.92);
            let y: f32 = rng.random_range(HORIZON + 0.1..0.92);
            let region = (
                x.min(x + vx) - half * 1.2 - 0.01,
                y.min(y + vy) - half,
                x.max(x + vx) + half * 1.2 + 0.02,
                y.max(y + vy) + half * 1.3,
            );
            if regions.iter().any(|r| overlaps(*r, region)) {
                continue;
            }
            let shape = [Shape::Rect, Shape::Circle, Shape::Triangle][rng.random_range(0..3)];
            let colour = rgb(DISTRACTOR_COLOURS[rng.random_range(0..DISTRACTOR_COLOURS.len())]);
            regions.push(region);
            placed.push(Distractor { shape, colour, x, y, half, vx, vy });
            break;
        }
    }
    placed
}

/// Pixels a distractor can touch in any frame, camera jitter and a margin included.
fn distractor_box(d: &Distractor, camera: &[(f32, f32)], size: u32) -> PixelBox {
    let s = size as f32;
    let (mut cx0, mut cy0, mut cx1, mut cy1) = (0.0f32, 0.0f32, 0.0f32, 0.0f32);
    for &(x, y) in camera {
        cx0 = cx0.min(x);
        cy0 = cy0.min(y);
        cx1 = cx1.max(x);
        cy1 = cy1.max(y);
    }
    let x0 = d.x.min(d.x + d.vx) - d.half * 1.2 - 0.01 + cx0;
    let x1 = d.x.max(d.x + d.vx) + d.half * 1.2 + 0.02 + cx1;
    let y0 = d.y.min(d.y + d.vy) - d.half + cy0;
    let y1 = d.y.max(d.y + d.vy) + d.half * 1.3 + cy1;
    let px = |v: f32| (v * s).clamp(0.0, s);
    PixelBox {
        x0: (px(x0).floor() as u32).saturating_sub(2),
        y0: (px(y0).floor() as u32).saturating_sub(2),
        x1: (px(x1).ceil() as u32 + 2).min(size),
        y1: (px(y1).ceil() as u32 + 2).min(size),
    }
}

fn render_video(
    scene: &Scene,
    first: bool,
    distractors: &[Distractor],
    frames: usize,
    size: u32,
) -> Vec<Arc<RgbImage>> {
    let reversal = scene.task.mirror_is_reversal();
    (0..frames)
        .map(|t| {
            // The mirror of a reversal task is the first member played backwards.
            let src = if !first && reversal { frames - 1 - t } else { t };
            let p = scene.progress(src, frames);
            let dir = if first || reversal { 1.0 } else { -1.0 };
            let u = if frames > 1 { t as f32 / (frames - 1) as f32 } else { 0.0 };
            Arc::new(render_frame(scene, p, dir, scene.camera[src], distractors, u, size))
        })
        .collect()
}

fn check_config(cfg: &SynthConfig) -> Result<()> {
    if cfg.videos == 0 {
        return Err(Error::invalid("synthetic", "the number of videos must be at least 1"));
    }
    if !(2..=256).contains(&cfg.frames) {
        return Err(Error::invalid(
            "synthetic",
            format!("frames per video must be 2 to 256, got {}", cfg.frames),
        ));
    }
    if !(16..=512).contains(&cfg.size) {
        return Err(Error::invalid(
            "synthetic",
            format!("the frame size must be 16 to 512 pixels, got {}", cfg.size),
        ));
    }
    Ok(())
}

/// The videos of a configuration, rendered one pair at a time. Pair k takes the k-th task of a
/// seeded shuffle of the grammar's pairs (a new shuffle each time all have been used).
pub struct SynthVideos {
    cfg: SynthConfig,
    firsts: Vec<Task>,
    order: Vec<Task>,
    next: usize,
    queued: Option<SynthVideo>,
}

impl SynthVideos {
    pub fn new(cfg: &SynthConfig) -> Result<SynthVideos> {
        check_config(cfg)?;
        let firsts = Task::all().into_iter().filter(|t| t.first).collect();
        Ok(SynthVideos { cfg: cfg.clone(), firsts, order: Vec::new(), next: 0, queued: None })
    }

    fn render_pair(&mut self, k: usize) -> (SynthVideo, Option<SynthVideo>) {
        let cfg = &self.cfg;
        let n = self.firsts.len();
        if k.is_multiple_of(n) {
            self.order = self.firsts.clone();
            let mut rng = StdRng::seed_from_u64(super::sampling::mix_seed(cfg.seed, (k / n) as u64, 1 << 40));
            self.order.shuffle(&mut rng);
        }
        let task = self.order[k % n];
        let mut rng = StdRng::seed_from_u64(super::sampling::mix_seed(cfg.seed, k as u64, 1 << 41));
        let scene = Scene::new(task, cfg.frames, cfg.size, &mut rng);
        let mut make = |member: usize| {
            let i = 2 * k + member;
            let first = member == 0;
            let distractors = draw_distractors(&scene, &mut rng);
            let frames = render_video(&scene, first, &distractors, cfg.frames, cfg.size);
            let t = if first { task } else { task.mirror() };
            SynthVideo {
                video_id: format!("SYN_{i:05}"),
                task: t,
                instruction: t.instruction(),
                frames,
                distractors: distractors.iter().map(|d| distractor_box(d, &scene.camera, cfg.size)).collect(),
            }
        };
        let a = make(0);
        let b = if 2 * k + 1 < cfg.videos { Some(make(1)) } else { None };
        (a, b)
    }
}

impl Iterator for SynthVideos {
    type Item = SynthVideo;
    fn next(&mut self) -> Option<SynthVideo> {
        if let Some(v) = self.queued.take() {
            self.next += 1;
            return Some(v);
        }
        if self.next >= self.cfg.videos {
            return None;
        }
        let (a, b) = self.render_pair(self.next / 2);
        self.queued = b;
        self.next += 1;
        Some(a)
    }
}

/// The annotation row of a video: one clip over all its frames (30 fps timestamps).
pub fn annotation(v: &SynthVideo) -> Annotation {
    let n = v.frames.len() as u32;
    let [verb, verb_class, noun, noun_class, all_nouns, all_noun_classes] = v.task.epic_fields();
    Annotation {
        narration_id: format!("{}_0", v.video_id),
        participant_id: "SYN".into(),
        video_id: v.video_id.clone(),
        narration_timestamp: timestamp(1, 30.0),
        start_timestamp: timestamp(1, 30.0),
        stop_timestamp: timestamp(n, 30.0),
        start_frame: 1,
        stop_frame: n,
        narration: v.instruction.clone(),
        verb,
        verb_class,
        noun,
        noun_class,
        all_nouns,
        all_noun_classes,
    }
}

fn write_video(dir: &Path, v: &SynthVideo) -> Result<()> {
    let vdir = dir.join(&v.video_id);
    std::fs::create_dir_all(&vdir)
        .map_err(|source| Error::Io { path: vdir.display().to_string(), source })?;
    for (k, f) in v.frames.iter().enumerate() {
        write_jpeg(&frame_path(dir, &v.video_id, k as u32 + 1), f, 90)?;
    }
    Ok(())
}

/// What [`write_epic`] wrote.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct WriteSummary {
    pub annotations: PathBuf,
    pub videos: usize,
    pub frames: usize,
    pub instructions: usize,
}

/// Renders and writes a configuration's videos in the EPIC-KITCHENS layout, one pair in memory at
/// a time: `<dir>/<video_id>/frame_%010d.jpg` (JPEG, quality 90) and `<dir>/annotations.csv`.
/// `progress` gets (videos written, videos in all).
pub fn write_epic(
    cfg: &SynthConfig,
    dir: &Path,
    mut progress: impl FnMut(usize, usize),
) -> Result<WriteSummary> {
    let videos = SynthVideos::new(cfg)?;
    std::fs::create_dir_all(dir).map_err(|source| Error::Io { path: dir.display().to_string(), source })?;
    let mut rows = Vec::with_capacity(cfg.videos);
    let mut frames = 0;
    for (i, v) in videos.enumerate() {
        write_video(dir, &v)?;
        frames += v.frames.len();
        rows.push(annotation(&v));
        progress(i + 1, cfg.videos);
    }
    let csv = dir.join("annotations.csv");
    write_annotations(&csv, &rows)?;
    let mut texts: Vec<&str> = rows.iter().map(|r| r.narration.as_str()).collect();
    texts.sort_unstable();
    texts.dedup();
    Ok(WriteSummary { annotations: csv, videos: rows.len(), frames, instructions: texts.len() })
}

impl SyntheticSet {
    /// Renders all of `cfg`'s videos into memory.
    pub fn generate(cfg: &SynthConfig) -> Result<SyntheticSet> {
        Ok(SyntheticSet { config: cfg.clone(), videos: SynthVideos::new(cfg)?.collect() })
    }

    /// One annotation row per video.
    pub fn annotations(&self) -> Vec<Annotation> {
        self.videos.iter().map(annotation).collect()
    }

    /// Distinct instructions in the set.
    pub fn instruction_count(&self) -> usize {
        let mut seen: Vec<&str> = self.videos.iter().map(|v| v.instruction.as_str()).collect();
        seen.sort_unstable();
        seen.dedup();
        seen.len()
    }

    /// A dataset over the frames in memory.
    pub fn into_dataset(self) -> Result<Dataset> {
        let rows = self.annotations();
        let name = format!(
            "synthetic ({} videos of {} frames at {} px, seed {})",
            self.config.videos, self.config.frames, self.config.size, self.config.seed
        );
        let source =
            MemoryFrames { videos: self.videos.into_iter().map(|v| (v.video_id, v.frames)).collect() };
        Dataset::from_annotations(name, &rows, Arc::new(source))
    }

    /// Writes the set in the EPIC-KITCHENS layout (see [`write_epic`]); returns the annotation
    /// file's path.
    pub fn write_epic(&self, dir: &Path, mut progress: impl FnMut(usize, usize)) -> Result<PathBuf> {
        std::fs::create_dir_all(dir)
            .map_err(|source| Error::Io { path: dir.display().to_string(), source })?;
        for (i, v) in self.videos.iter().enumerate() {
            write_video(dir, v)?;
            progress(i + 1, self.videos.len());
        }
        let csv = dir.join("annotations.csv");
        write_annotations(&csv, &self.annotations())?;
        Ok(csv)
    }
}

/// Writes an RGB image as a JPEG file.
pub fn write_jpeg(path: &Path, img: &RgbImage, quality: u8) -> Result<()> {
    let io = |source: std::io::Error| Error::Io { path: path.display().to_string(), source };
    let file = std::fs::File::create(path).map_err(io)?;
    let mut w = std::io::BufWriter::new(file);
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut w, quality)
        .encode_image(img)
        .map_err(|e| io(std::io::Error::other(e.to_string())))?;
    std::io::Write::flush(&mut w).map_err(io)
}

/// Frames held in memory, by video.
pub struct MemoryFrames {
    pub videos: HashMap<String, Vec<Arc<RgbImage>>>,
}

impl FrameSource for MemoryFrames {
    fn describe(&self) -> String {
        format!("{} videos in memory", self.videos.len())
    }
    fn has_video(&self, video_id: &str) -> bool {
        self.videos.contains_key(video_id)
    }
    fn load(&self, video_id: &str, frame: u32) -> std::result::Result<Arc<RgbImage>, FrameError> {
        self.videos
            .get(video_id)
            .and_then(|v| v.get((frame as usize).wrapping_sub(1)))
            .cloned()
            .ok_or(FrameError::Missing)
    }
}
