//! The DecisionNCE objective on a batch of B segments of F frames with their B instructions.
//!
//! Inputs: visual embeddings `v` [B, F, D] (the frames of each segment in time order) and text
//! embeddings `t` [B, D]. Every variant builds one vector `u_i` per segment, then
//! `reward = u t̂^T` [B, B] with `t̂_j = t_j / |t_j|`, and
//! `loss = (CE(reward, diag) + CE(reward^T, diag)) / 2`, as the official code does. With
//! `n(x) = x / |x|` and `s` the logit scale (100 by default):
//!
//! - **P** (potential-based reward): `u_i = s (sum_{f >= F/2} n(v_if) - sum_{f < F/2} n(v_if))`,
//!   so for F = 2 `reward_ij = s (cos(goal_i, t_j) - cos(start_i, t_j))`. For F > 2 this is the
//!   official code's later half minus earlier half of the per-frame similarities (its
//!   `torch.chunk(.., 2)` halves summed over the frame axis); summing the frames before the
//!   similarity instead of after is the same number by linearity and needs one matmul instead of
//!   F. F must be even: for odd F the official halves have different lengths (F = 3 only
//!   broadcasts by accident, F >= 5 fails), so there is no definition to follow.
//! - **T** (transition-direction reward): `u_i = s sum_{k < F-1} d_ik / (|d_ik| + 1e-6)` with
//!   `d_ik = v_i,k+1 - v_ik`, the official code's sum of the F - 1 consecutive transitions, each
//!   normalised with the 1e-6 on its norm. F frames give F - 1 transitions: the paper's "4 frames"
//!   ablation formula, with 4 transitions, is F = 5 here.
//! - **Clip** (the single-frame baseline): `u_i = s n(v_i,F-1)`, image-text InfoNCE on the goal
//!   (last) frame; the other frames get zero gradient. Any F >= 1.
//!
//! Normalisation follows the official code exactly: frames (P, Clip) and texts are divided by
//! their plain norm, `x / x.norm()` (as OpenAI's CLIP does too; not `F.normalize`'s
//! `x / max(|x|, eps)`), and T's transitions by `norm + 1e-6`. So an all-zero text row or an
//! all-zero frame of P or Clip has no direction and makes the loss NaN, as it does in PyTorch,
//! while a zero transition (two identical frames) contributes 0. The norms are computed
//! scale-safely (see [`Combine`]), so inputs scaled by 1e30 or 1e-30 give the float64 answer.
//! [`Objective::check_values`] finds such rows and non-finite values on the host, before any
//! device work, naming the rows; training does not call it (it would read the embeddings back
//! every step) and relies on its check of the loss instead.
//!
//! Everything runs on the device (normalise-and-combine kernel, the engine's matmul, the fused
//! cross-entropy) and is recorded on the tape, so `loss.backward()` gives the gradients with
//! respect to both embeddings.

use crate::error::{Error, Result};
use crate::gpu::Gpu;
use crate::ops::MatmulOptions;
use crate::ops::infonce::{Combine, MAX_VECTORS, normalize_combine, symmetric_cross_entropy_with};
use crate::tensor::Tensor;
use std::fmt;

/// The logit scale of the official training (a fixed 1 / temperature).
pub const DEFAULT_LOGIT_SCALE: f32 = 100.0;
/// Added to the norm of each transition vector in T, as the official code does.
pub const TRANSITION_EPS: f32 = 1e-6;
/// The most a learned logit scale reaches: CLIP clips `exp(logit_scale)` at 100.
pub const MAX_LOGIT_SCALE: f32 = 100.0;

/// The logit scale of a training run: fixed, as in the official run, or learned as CLIP learns
/// it (`exp` of a trainable scalar, the model's `logit_scale`, clamped at [`MAX_LOGIT_SCALE`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum LogitScale {
    Fixed(f32),
    Learned,
}

impl LogitScale {
    /// `learn`, or a number (the fixed scale; its range is checked where it is used).
    pub fn parse(s: &str) -> Result<Self> {
        let s = s.trim();
        if s.eq_ignore_ascii_case("learn") {
            return Ok(LogitScale::Learned);
        }
        s.parse::<f32>()
            .map(LogitScale::Fixed)
            .map_err(|_| Error::invalid("logit scale", format!("expected a number or 'learn', got '{s}'")))
    }

    /// The fixed scale, or `None` when it is learned.
    pub fn fixed(self) -> Option<f32> {
        match self {
            LogitScale::Fixed(s) => Some(s),
            LogitScale::Learned => None,
        }
    }
}

impl fmt::Display for LogitScale {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            LogitScale::Fixed(s) => write!(f, "{s}"),
            LogitScale::Learned => f.write_str("learn"),
        }
    }
}

/// The scale `min(exp(log_scale), 100)` of a learned logit scale [] (on the tape: no gradient
/// reaches `log_scale` while the scale is clamped, as in CLIP's forward).
pub fn learned_scale(log_scale: &Tensor) -> Result<Tensor> {
    let cap = Tensor::full(log_scale.gpu(), &[], MAX_LOGIT_SCALE)?;
    log_scale.exp()?.minimum(&cap)
}

/// Which reward the objective contrasts.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Variant {
    /// DecisionNCE-P: difference of the goal and start frames' cosine similarities.
    P,
    /// DecisionNCE-T: cosine similarity of the start-to-goal transition direction.
    T,
    /// CLIP: image-text InfoNCE on the goal frame alone.
    Clip,
}

impl Variant {
    /// Every name [`Variant::parse`] accepts (case-insensitive), with its variant.
    pub const NAMES: [(&'static str, Variant); 5] = [
        ("decisionnce-t", Variant::T),
        ("t", Variant::T),
        ("decisionnce-p", Variant::P),
        ("p", Variant::P),
        ("clip", Variant::Clip),
    ];

    /// One of [`Variant::NAMES`], case-insensitive; anything else is an error listing them.
    pub fn parse(s: &str) -> Result<Self> {
        let key = s.trim().to_ascii_lowercase();
        if let Some(&(_, v)) = Self::NAMES.iter().find(|(name, _)| *name == key) {
            return Ok(v);
        }
        let names: Vec<&str> = Self::NAMES.iter().map(|(name, _)| *name).collect();
        Err(Error::invalid(
            "variant",
            format!("unknown variant '{}': expected one of {}", s.trim(), names.join(", ")),
        ))
    }
    pub fn name(self) -> &'static str {
        match self {
            Self::P => "p",
            Self::T => "t",
            Self::Clip => "clip",
        }
    }
}

impl fmt::Display for Variant {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for Variant {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        Self::parse(s)
    }
}

/// The objective's configuration.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Objective {
    pub variant: Variant,
    /// Frames per segment, F (2: start and goal).
    pub frames: usize,
    pub logit_scale: f32,
    /// Each segment played backwards is also a negative of every instruction (P and T: its
    /// reward is the negated one), so an instruction must prefer its segment's direction of
    /// change over the opposite one.
    pub reversed_negatives: bool,
    /// Weight of an auxiliary CLIP loss on the goal (last) frame added to P's or T's loss (0:
    /// none). From random weights the direction of change alone does not teach the towers which
    /// object changed; the goal frame against its instruction does.
    pub aux_clip: f32,
}

/// The loss `[1]` and the reward matrix [B, B] (`reward[i, j]`: segment i against instruction j,
/// logit scale included). Both are on the tape.
pub struct ObjectiveOutput {
    pub loss: Tensor,
    pub reward: Tensor,
}

impl Objective {
    /// `variant` on start-goal pairs (F = 2) at the default logit scale.
    pub fn new(variant: Variant) -> Self {
        Self {
            variant,
            frames: 2,
            logit_scale: DEFAULT_LOGIT_SCALE,
            reversed_negatives: false,
            aux_clip: 0.0,
        }
    }
    pub fn with_frames(self, frames: usize) -> Self {
        Self { frames, ..self }
    }
    pub fn with_logit_scale(self, logit_scale: f32) -> Self {
        Self { logit_scale, ..self }
    }
    pub fn with_reversed_negatives(self, reversed_negatives: bool) -> Self {
        Self { reversed_negatives, ..self }
    }
    pub fn with_aux_clip(self, aux_clip: f32) -> Self {
        Self { aux_clip, ..self }
    }

    /// The auxiliary CLIP objective on the same frames and scale, when it has a weight.
    fn aux(&self) -> Option<Objective> {
        (self.aux_clip > 0.0).then_some(Objective {
            variant: Variant::Clip,
            reversed_negatives: false,
            aux_clip: 0.0,
            ..*self
        })
    }

    /// Checks the frame count and logit scale.
    pub fn validate(&self) -> Result<()> {
        let op = "objective";
        let f = self.frames;
        let min = if self.variant == Variant::Clip { 1 } else { 2 };
        if f < min {
            return Err(Error::invalid(
                op,
                format!("{} needs at least {min} frames per segment, got {f}", self.variant),
            ));
        }
        if self.variant == Variant::P && !f.is_multiple_of(2) {
            return Err(Error::invalid(
                op,
                format!("p needs an even number of frames (earlier half against later half), got {f}"),
            ));
        }
        if self.reversed_negatives && self.variant == Variant::Clip {
            return Err(Error::invalid(
                op,
                "reversed segments as negatives need a direction of change (p or t), not clip's single frame",
            ));
        }
        if !self.aux_clip.is_finite() || self.aux_clip < 0.0 {
            return Err(Error::invalid(
                op,
                format!("the auxiliary CLIP weight must be finite and >= 0, got {}", self.aux_clip),
            ));
        }
        if self.aux_clip > 0.0 && self.variant == Variant::Clip {
            return Err(Error::invalid(
                op,
                "an auxiliary CLIP loss is for p and t; clip is that loss already",
            ));
        }
        if self.combine().vectors(f) > MAX_VECTORS {
            return Err(Error::invalid(op, format!("at most {MAX_VECTORS} frames per segment, got {f}")));
        }
        if !self.logit_scale.is_finite() || self.logit_scale <= 0.0 {
            return Err(Error::invalid(
                op,
                format!("the logit scale must be finite and > 0, got {}", self.logit_scale),
            ));
        }
        Ok(())
    }

    /// How the kernel combines each segment's frames for this variant.
    pub fn combine(&self) -> Combine {
        let (f, s) = (self.frames, self.logit_scale);
        match self.variant {
            Variant::P => {
                Combine { transitions: false, neg_end: f / 2, pos_begin: f / 2, eps: 0.0, scale: s }
            }
            Variant::T => {
                Combine { transitions: true, neg_end: 0, pos_begin: 0, eps: TRANSITION_EPS, scale: s }
            }
            Variant::Clip => {
                Combine { transitions: false, neg_end: 0, pos_begin: f.saturating_sub(1), eps: 0.0, scale: s }
            }
        }
    }

    /// Checks visual [B, F, D] and text [B, D] against each other and this configuration;
    /// returns (B, F, D).
    pub fn check_shapes(&self, visual: &[usize], text: &[usize]) -> Result<(usize, usize, usize)> {
        let op = "objective";
        self.validate()?;
        let &[b, f, d] = visual else {
            return Err(Error::shape(
                op,
                format!("visual must be [B, F, D], got {visual:?} (rank {})", visual.len()),
            ));
        };
        let &[bt, dt] = text else {
            return Err(Error::shape(op, format!("text must be [B, D], got {text:?} (rank {})", text.len())));
        };
        if f != self.frames {
            return Err(Error::shape(
                op,
                format!("expected {} frames per segment, visual {visual:?} has {f}", self.frames),
            ));
        }
        if b != bt {
            return Err(Error::shape(
                op,
                format!("batch sizes differ: visual {visual:?} has B = {b}, text {text:?} has B = {bt}"),
            ));
        }
        if d != dt {
            return Err(Error::shape(
                op,
                format!("embedding widths differ: visual {visual:?} has D = {d}, text {text:?} has D = {dt}"),
            ));
        }
        if b == 0 || d == 0 {
            return Err(Error::shape(op, format!("needs B >= 1 and D >= 1, got visual {visual:?}")));
        }
        Ok((b, f, d))
    }

    /// Checks embedding values on the host before they reach the device: every value finite, and
    /// no row the objective must divide by its plain norm all zero (every text row; every frame
    /// of P, the goal frame of Clip; T's transitions carry an eps and may be zero). `visual` is
    /// [b, f, d] and `text` [b, d] as [`Objective::check_shapes`] accepts them. The error names
    /// the rows (the first few, and how many more).
    pub fn check_values(&self, visual: &[f32], text: &[f32], b: usize, f: usize, d: usize) -> Result<()> {
        let op = "objective";
        if visual.len() != b * f * d || text.len() != b * d {
            return Err(Error::shape(
                op,
                format!(
                    "{} visual and {} text values for B = {b}, F = {f}, D = {d}",
                    visual.len(),
                    text.len()
                ),
            ));
        }
        let c = self.combine();
        let mut problems = Vec::new();
        for s in 0..b {
            for k in 0..f {
                let row = &visual[(s * f + k) * d..(s * f + k + 1) * d];
                let divided = !c.transitions && k < c.vectors(f) && c.used(k) && c.eps == 0.0;
                check_row(&mut problems, &frame_row("visual", s, f, k), row, divided);
            }
        }
        for s in 0..b {
            check_row(&mut problems, &format!("text row {s}"), &text[s * d..(s + 1) * d], true);
        }
        if problems.is_empty() {
            return Ok(());
        }
        Err(Error::invalid(op, format!("{}{}", list_rows(&problems), ZERO_ROW_NOTE)))
    }

    /// Checks what the objective computed (read back): a finite loss, and finite rows of the
    /// reward [b, b] and of the gradients [b, f, d] and [b, d]. The error names the rows.
    pub fn check_result(
        &self,
        loss: f32,
        reward: &[f32],
        grad_visual: &[f32],
        grad_text: &[f32],
        (b, f, d): (usize, usize, usize),
    ) -> Result<()> {
        let mut problems = Vec::new();
        if !loss.is_finite() {
            problems.push(format!("the loss is {}", value_name(loss)));
        }
        for (s, row) in reward.chunks(b.max(1)).take(b).enumerate() {
            check_row(&mut problems, &format!("reward row {s} (segment {s})"), row, false);
        }
        for s in 0..b {
            for k in 0..f {
                if let Some(row) = grad_visual.get((s * f + k) * d..(s * f + k + 1) * d) {
                    check_row(&mut problems, &frame_row("grad_visual", s, f, k), row, false);
                }
            }
            if let Some(row) = grad_text.get(s * d..(s + 1) * d) {
                check_row(&mut problems, &format!("grad_text row {s}"), row, false);
            }
        }
        if problems.is_empty() {
            return Ok(());
        }
        Err(Error::invalid(
            "objective",
            format!("the {} result is not finite: {}", self.variant, list_rows(&problems)),
        ))
    }

    /// The per-segment vectors u [B, D] (logit scale included).
    pub fn segment_vectors(&self, visual: &Tensor) -> Result<Tensor> {
        self.validate()?;
        normalize_combine(visual, self.combine())
    }

    /// The reward matrix [B, B].
    pub fn reward(&self, visual: &Tensor, text: &Tensor) -> Result<Tensor> {
        self.check_shapes(visual.shape(), text.shape())?;
        self.reward_of(visual, &text.l2_normalize(0.0)?)
    }

    /// The reward matrix against texts already normalised (shapes checked by the caller).
    fn reward_of(&self, visual: &Tensor, text_unit: &Tensor) -> Result<Tensor> {
        let u = normalize_combine(visual, self.combine())?;
        u.matmul_t(text_unit, MatmulOptions { trans_a: false, trans_b: true })
    }

    /// The loss and the reward matrix.
    pub fn forward(&self, visual: &Tensor, text: &Tensor) -> Result<ObjectiveOutput> {
        self.forward_scaled(visual, text, None)
    }

    /// [`Objective::forward`] with the reward also multiplied by the learned scale of
    /// `log_scale` [] ([`learned_scale`]), which gets its gradient on the backward. With
    /// `log_scale` `None`, the plain forward. The auxiliary CLIP loss, when it has a weight, is
    /// added on the same normalised texts and scale.
    pub fn forward_scaled(
        &self,
        visual: &Tensor,
        text: &Tensor,
        log_scale: Option<&Tensor>,
    ) -> Result<ObjectiveOutput> {
        if let Some(l) = log_scale
            && l.numel() != 1
        {
            return Err(Error::shape(
                "objective",
                format!("the learned logit scale must be one number, got shape {:?}", l.shape()),
            ));
        }
        self.check_shapes(visual.shape(), text.shape())?;
        let scale = log_scale.map(learned_scale).transpose()?;
        let scaled = |r: Tensor| match &scale {
            Some(s) => r.mul(s),
            None => Ok(r),
        };
        let text_unit = text.l2_normalize(0.0)?;
        let reward = scaled(self.reward_of(visual, &text_unit)?)?;
        let mut loss = symmetric_cross_entropy_with(&reward, self.reversed_negatives)?;
        if let Some(aux) = self.aux() {
            let aux_reward = scaled(aux.reward_of(visual, &text_unit)?)?;
            loss = loss.add(&symmetric_cross_entropy_with(&aux_reward, false)?.scale(self.aux_clip)?)?;
        }
        Ok(ObjectiveOutput { loss, reward })
    }
}

/// The objective of host embeddings, read back: what `decisionnce loss` writes.
#[derive(Clone, Debug, PartialEq)]
pub struct Evaluation {
    pub loss: f32,
    /// [B, B], logit scale included.
    pub reward: Vec<f32>,
    /// d loss / d visual [B, F, D].
    pub grad_visual: Vec<f32>,
    /// d loss / d text [B, D].
    pub grad_text: Vec<f32>,
    /// (B, F, D).
    pub dims: (usize, usize, usize),
}

impl Objective {
    /// The loss, reward matrix and both gradients of visual [B, F, D] and text [B, D] given as
    /// host values: the shapes and values are checked first ([`Objective::check_shapes`],
    /// [`Objective::check_values`]), then the objective runs forward and backward on `gpu` and
    /// everything is read back. The result is not checked: see [`Evaluation::check`].
    pub fn evaluate(
        &self,
        gpu: &Gpu,
        (visual, vshape): (&[f32], &[usize]),
        (text, tshape): (&[f32], &[usize]),
    ) -> Result<Evaluation> {
        let (b, f, d) = self.check_shapes(vshape, tshape)?;
        self.check_values(visual, text, b, f, d)?;
        let v = Tensor::parameter(gpu, visual, vshape)?;
        let t = Tensor::parameter(gpu, text, tshape)?;
        let out = self.forward(&v, &t)?;
        out.loss.backward()?;
        let missing = || Error::Autograd("no gradient reached the embeddings".into());
        Ok(Evaluation {
            loss: out.loss.item()?,
            reward: out.reward.to_vec()?,
            grad_visual: v.grad().ok_or_else(missing)?.to_vec()?,
            grad_text: t.grad().ok_or_else(missing)?.to_vec()?,
            dims: (b, f, d),
        })
    }
}

impl Evaluation {
    /// [`Objective::check_result`] on what `obj` computed: a finite loss, reward and gradients.
    pub fn check(&self, obj: &Objective) -> Result<()> {
        obj.check_result(self.loss, &self.reward, &self.grad_visual, &self.grad_text, self.dims)
    }
}

/// Explains an all-zero row after [`Objective::check_values`]'s list.
const ZERO_ROW_NOTE: &str = " (rows are divided by their norm, x / |x|, as in the official code, so they must be finite and not all zero)";

/// `visual row 3 (segment 1, frame 1)`: row s f + k of a [B, F, D] tensor.
fn frame_row(tensor: &str, s: usize, f: usize, k: usize) -> String {
    format!("{tensor} row {} (segment {s}, frame {k})", s * f + k)
}

fn value_name(x: f32) -> String {
    if x.is_nan() { "NaN".into() } else { x.to_string() }
}

/// Adds to `problems` what is wrong with `row`: a non-finite value, or (when it must be
/// normalised) all zeros.
fn check_row(problems: &mut Vec<String>, name: &str, row: &[f32], must_normalise: bool) {
    if let Some(&x) = row.iter().find(|x| !x.is_finite()) {
        problems.push(format!("{name} holds {}", value_name(x)));
    } else if must_normalise && row.iter().all(|&x| x == 0.0) {
        problems.push(format!("{name} is all zero"));
    }
}

/// The first few of `problems` joined, and how many more there are.
fn list_rows(problems: &[String]) -> String {
    const SHOWN: usize = 5;
    let mut s = problems.iter().take(SHOWN).cloned().collect::<Vec<_>>().join("; ");
    if problems.len() > SHOWN {
        s.push_str(&format!("; and {} more", problems.len() - SHOWN));
    }
    s
}

/// The objective on the CPU in f64, with its gradients (for tests and `decisionnce loss
/// --frames-check`).
pub mod cpu {
    use super::Objective;
    use crate::ops::infonce::{Combine, cpu};

    /// Loss, reward [B, B], d loss / d visual [B, F, D] and d loss / d text [B, D].
    pub struct Reference {
        pub loss: f64,
        pub reward: Vec<f64>,
        pub grad_visual: Vec<f64>,
        pub grad_text: Vec<f64>,
    }

    /// Evaluates `obj` on visual [b, f, d] and text [b, d] (shapes as `Objective::check_shapes`
    /// accepts them).
    pub fn objective(
        obj: &Objective,
        visual: &[f32],
        text: &[f32],
        b: usize,
        f: usize,
        d: usize,
    ) -> Reference {
        let (v, t) = (cpu::to_f64(visual), cpu::to_f64(text));
        let c = obj.combine();
        let norm = Combine::normalize(0.0);
        let u = cpu::combine(&v, b, f, d, &c);
        let tn = cpu::combine(&t, b, 1, d, &norm);
        let dot = |x: &[f64], y: &[f64]| x.iter().zip(y).map(|(a, b)| a * b).sum::<f64>();
        let mut reward = vec![0.0; b * b];
        for i in 0..b {
            for j in 0..b {
                reward[i * b + j] = dot(&u[i * d..(i + 1) * d], &tn[j * d..(j + 1) * d]);
            }
        }
        let (loss, dr) = cpu::symmetric_cross_entropy_with(&reward, b, obj.reversed_negatives);
        let (mut du, mut dt) = (vec![0.0; b * d], vec![0.0; b * d]);
        for i in 0..b {
            for j in 0..b {
                let g = dr[i * b + j];
                for k in 0..d {
                    du[i * d + k] += g * tn[j * d + k];
                    dt[j * d + k] += g * u[i * d + k];
                }
            }
        }
        let mut out = Reference {
            loss,
            reward,
            grad_visual: cpu::combine_backward(&v, &du, b, f, d, &c),
            grad_text: cpu::combine_backward(&t, &dt, b, 1, d, &norm),
        };
        if let Some(aux) = obj.aux() {
            let w = obj.aux_clip as f64;
            let a = objective(&aux, visual, text, b, f, d);
            out.loss += w * a.loss;
            out.grad_visual.iter_mut().zip(&a.grad_visual).for_each(|(g, x)| *g += w * x);
            out.grad_text.iter_mut().zip(&a.grad_text).for_each(|(g, x)| *g += w * x);
        }
        out
    }
}
