//! The paper's baselines as objectives of this engine: VIP, LIV and R3M, written from the
//! official code (facebookresearch/vip `vip/trainer.py`, penn-pal-lab/LIV `liv/trainer.py`,
//! facebookresearch/r3m `r3m/trainer.py`), on visual embeddings [B, F, D] stacked in the official
//! order and text embeddings [B, D]. With `sim` VIP's and R3M's `-|x - y|` (not squared) or
//! LIV's cosine, and eps = 1e-8:
//!
//! - **VIP** (F = 4: o_0, o_g, o_s, o_{s+1}; vision only). V(o, g) = sim(o, g), r = -1:
//!   `(1 - gamma) mean(-V(o_0, g)) + log(eps + mean(exp(-(r + gamma V(o_{s+1}, g) - V(o_s, g)))))`,
//!   plus, with N negatives, the same log-mean-exp over the (o_s, o_{s+1}) of clip (i + k) mod B
//!   paired with clip i's goal, k = 1..N, all N B terms in one mean. The official code draws the
//!   negatives by random permutation; here they are these deterministic shifts, which need no
//!   random state, are the same on resume, and never pair a clip with itself when B > N.
//! - **LIV** (F = 5: VIP's four and a frame from the clip's last 5%). Cosine similarity, every
//!   V divided by (1 - gamma): CLIP's symmetric cross-entropy of the fifth frame against the
//!   instruction with logits = cosine (no temperature), plus VIP on the images, plus VIP with
//!   the instruction's embedding as the goal, weights 1.
//! - **R3M** (F = 5: o_0, o_g, o_s0 < o_s1 < o_s2). The time-contrastive term on -L2 with N
//!   negatives of other clips per anchor, and the language term: a reward head (an MLP on
//!   `[phi(o_0), phi(o_t), psi(l)]`, [`RewardHead`]) scoring (o_0, o_g), (o_0, o_s1), (o_0, o_s2)
//!   against the hard negatives (o_0, o_0), (o_0, o_s0), (o_0, o_s1) and N pairs of other clips
//!   with the same instruction, as in the official code. psi is this project's text tower (the
//!   original used a frozen DistilBERT).
//!
//! VIP and R3M also penalise the embeddings' L1 and L2 norms in training ([`Baseline::penalty`]);
//! [`Baseline::objective`] is the objective alone, as `decisionnce loss` computes it.

use super::objective::{Objective, Variant};
use crate::data::sampling::SamplingMode;
use crate::error::{Error, Result};
use crate::gpu::Gpu;
use crate::nn::Linear;
use crate::ops::similarity::{Metric, contrast_rows, log_mean_exp, pair_similarity};
use crate::tensor::Tensor;
use rand::{Rng, SeedableRng};
use std::fmt;

/// The epsilon of the official code's logs.
pub const EPSILON: f32 = 1e-8;
/// VIP's and LIV's discount.
pub const DEFAULT_GAMMA: f32 = 0.98;
/// Negatives from other clips: VIP's Ego4D config, LIV's and R3M's code.
pub const DEFAULT_NEGATIVES: usize = 3;
/// R3M's reward head width (its config's `hidden_dim`).
pub const DEFAULT_HIDDEN: usize = 1024;
/// The prefix of the reward head's tensors in a checkpoint (R3M's own module name).
pub const HEAD_PREFIX: &str = "lang_rew.pred";
/// The linear layers' indices in the head's `nn.Sequential` (ReLUs between them).
const HEAD_LAYERS: [usize; 5] = [0, 2, 4, 6, 8];

/// Which baseline.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum BaselineKind {
    Vip,
    Liv,
    R3m,
}

impl BaselineKind {
    pub const ALL: [BaselineKind; 3] = [BaselineKind::Vip, BaselineKind::Liv, BaselineKind::R3m];

    pub fn name(self) -> &'static str {
        match self {
            Self::Vip => "vip",
            Self::Liv => "liv",
            Self::R3m => "r3m",
        }
    }

    /// `vip`, `liv` or `r3m`, case-insensitive.
    pub fn parse(s: &str) -> Option<Self> {
        let key = s.trim().to_ascii_lowercase();
        Self::ALL.into_iter().find(|k| k.name() == key)
    }

    /// Frames per clip, in the stacking order of the module documentation.
    pub fn frames(self) -> usize {
        match self {
            Self::Vip => 4,
            Self::Liv | Self::R3m => 5,
        }
    }

    /// The loader's frame sampling for this baseline.
    pub fn sampling(self) -> SamplingMode {
        match self {
            Self::Vip => SamplingMode::Vip,
            Self::Liv => SamplingMode::Liv,
            Self::R3m => SamplingMode::R3m,
        }
    }

    /// Whether the objective reads the text embeddings (VIP does not).
    pub fn uses_text(self) -> bool {
        self != Self::Vip
    }
}

impl fmt::Display for BaselineKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// A baseline with its settings (the official values by default).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Baseline {
    pub kind: BaselineKind,
    /// Discount (VIP, LIV).
    pub gamma: f32,
    /// Negatives from other clips, N.
    pub negatives: usize,
    /// Weights of the mean L1 and L2 norms of the visual embeddings in training (VIP, R3M).
    pub l1: f32,
    pub l2: f32,
    /// R3M's reward head width.
    pub hidden: usize,
}

impl Baseline {
    /// The official settings: gamma 0.98 and 3 negatives; L1 and L2 weights 1e-3 for VIP (its
    /// Ego4D config), 1e-5 for R3M, none for LIV (its trainer has none).
    pub fn official(kind: BaselineKind) -> Self {
        let penalty = match kind {
            BaselineKind::Vip => 1e-3,
            BaselineKind::Liv => 0.0,
            BaselineKind::R3m => 1e-5,
        };
        Baseline {
            kind,
            gamma: DEFAULT_GAMMA,
            negatives: DEFAULT_NEGATIVES,
            l1: penalty,
            l2: penalty,
            hidden: DEFAULT_HIDDEN,
        }
    }

    /// Checks the settings' ranges (named as `train`'s flags).
    pub fn validate(&self) -> Result<()> {
        let bad = |d: String| Err(Error::invalid(self.kind.name(), d));
        if !(self.gamma.is_finite() && (0.0..1.0).contains(&self.gamma)) {
            return bad(format!("gamma (--gamma) must be in [0, 1), got {}", self.gamma));
        }
        // A bound against typos: R3M's head scores 3 (N + 2) B pairs a step.
        if self.negatives > 64 {
            return bad(format!(
                "negatives (train: --baseline-negatives, loss: --negatives) must be at most 64, got {}",
                self.negatives
            ));
        }
        for (name, w) in [("--l1-weight", self.l1), ("--l2-weight", self.l2)] {
            if !(w.is_finite() && w >= 0.0) {
                return bad(format!("{name} must be a finite number >= 0, got {w}"));
            }
        }
        if self.hidden == 0 {
            return bad("the reward head width (--r3m-hidden) must be at least 1".into());
        }
        Ok(())
    }

    /// Checks visual [B, F, D] (F this baseline's frames) and, when it reads them, text [B, D];
    /// returns (B, F, D).
    pub fn check_shapes(&self, visual: &[usize], text: Option<&[usize]>) -> Result<(usize, usize, usize)> {
        let op = self.kind.name();
        let f = self.kind.frames();
        let &[b, vf, d] = visual else {
            return Err(Error::shape(op, format!("visual must be [B, {f}, D], got {visual:?}")));
        };
        if vf != f || b == 0 || d == 0 {
            return Err(Error::shape(
                op,
                format!(
                    "visual must be [B, {f}, D] with B, D >= 1 (the frames {}), got {visual:?}",
                    self.order()
                ),
            ));
        }
        if self.kind.uses_text() {
            let Some(text) = text else {
                return Err(Error::shape(op, format!("needs text [B, D] = [{b}, {d}]")));
            };
            if text != [b, d] {
                return Err(Error::shape(
                    op,
                    format!("text must be [B, D] = [{b}, {d}] to match visual, got {text:?}"),
                ));
            }
        }
        Ok((b, f, d))
    }

    /// The stacking order of the frames, in words.
    pub fn order(&self) -> &'static str {
        match self.kind {
            BaselineKind::Vip => "o_0, o_g, o_s, o_s+1",
            BaselineKind::Liv => "o_0, o_g, o_s, o_s+1, a frame of the last 5%",
            BaselineKind::R3m => "o_0, o_g, o_s0, o_s1, o_s2",
        }
    }

    /// The objective alone (no norm penalties), shape `[1]`. `head` is R3M's reward head.
    pub fn objective(&self, visual: &Tensor, text: &Tensor, head: Option<&RewardHead>) -> Result<Tensor> {
        self.validate()?;
        let text_shape = self.kind.uses_text().then(|| text.shape());
        let (b, _, d) = self.check_shapes(visual.shape(), text_shape)?;
        let n = self.negatives;
        match self.kind {
            BaselineKind::Vip => {
                let e = frames(visual, b, d)?;
                vip_loss(&e[0], &e[2], &e[3], &e[1], self.gamma, n, Metric::NegL2, 1.0)
            }
            BaselineKind::Liv => {
                // Logits = cosine: CLIP's loss on the fifth frame at logit scale 1.
                let clip = Objective::new(Variant::Clip).with_frames(5).with_logit_scale(1.0);
                let clip = clip.forward(visual, text)?.loss;
                let e = frames(&visual.l2_normalize(0.0)?, b, d)?;
                let t = text.l2_normalize(0.0)?;
                let scale = 1.0 / (1.0 - self.gamma);
                let images = vip_loss(&e[0], &e[2], &e[3], &e[1], self.gamma, n, Metric::Dot, scale)?;
                let language = vip_loss(&e[0], &e[2], &e[3], &t, self.gamma, n, Metric::Dot, scale)?;
                clip.add(&images)?.add(&language)
            }
            BaselineKind::R3m => {
                let head = head.ok_or_else(|| Error::invalid("r3m", "needs its reward head"))?;
                let e = frames(visual, b, d)?;
                time_contrastive(&e, n)?.add(&language_reward(&e, text, head, n)?)
            }
        }
    }

    /// `l1 mean(|e|_1) + l2 mean(|e|_2)` over every frame's embedding, or `None` when both
    /// weights are 0.
    pub fn penalty(&self, visual: &Tensor) -> Result<Option<Tensor>> {
        if self.l1 == 0.0 && self.l2 == 0.0 {
            return Ok(None);
        }
        let l1 = visual.abs()?.sum(-1, false)?.mean_all()?.scale(self.l1)?;
        let l2 = visual.square()?.sum(-1, false)?.sqrt()?.mean_all()?.scale(self.l2)?;
        Ok(Some(l1.add(&l2)?))
    }

    /// What training minimises: the objective and the penalties.
    pub fn loss(&self, visual: &Tensor, text: &Tensor, head: Option<&RewardHead>) -> Result<Tensor> {
        let loss = self.objective(visual, text, head)?;
        match self.penalty(visual)? {
            Some(p) => loss.add(&p),
            None => Ok(loss),
        }
    }
}

/// A baseline's objective of host embeddings with its gradients, read back: what
/// `decisionnce loss --variant vip|liv` writes.
#[derive(Clone, Debug, PartialEq)]
pub struct BaselineEvaluation {
    pub loss: f32,
    /// d loss / d visual [B, F, D].
    pub grad_visual: Vec<f32>,
    /// d loss / d text [B, D], for the objectives that read the text.
    pub grad_text: Option<Vec<f32>>,
}

impl Baseline {
    /// The objective alone (no penalties) of visual [B, F, D] and, for LIV, text [B, D] given as
    /// host values, forward and backward on `gpu`. Shapes and values are checked first (every
    /// value finite; for LIV's cosines no all-zero row), and the result after (finite). R3M
    /// needs its reward head's weights, so it is not evaluated here.
    pub fn evaluate(
        &self,
        gpu: &Gpu,
        (visual, vshape): (&[f32], &[usize]),
        text: Option<(&[f32], &[usize])>,
    ) -> Result<BaselineEvaluation> {
        let op = self.kind.name();
        if self.kind == BaselineKind::R3m {
            return Err(Error::invalid(op, "r3m needs its reward head's weights: evaluate it with train"));
        }
        let (b, f, d) = self.check_shapes(vshape, text.map(|t| t.1))?;
        let mut rows = vec![("visual", visual, b * f)];
        if self.kind.uses_text()
            && let Some((t, _)) = text
        {
            rows.push(("text", t, b));
        }
        for (name, values, count) in rows {
            for r in 0..count {
                let row = &values[r * d..(r + 1) * d];
                if row.iter().any(|x| !x.is_finite()) {
                    return Err(Error::invalid(
                        op,
                        format!("{name} row {r} holds a value that is not finite"),
                    ));
                }
                if self.kind == BaselineKind::Liv && row.iter().all(|&x| x == 0.0) {
                    return Err(Error::invalid(
                        op,
                        format!("{name} row {r} is all zero: its cosine is undefined"),
                    ));
                }
            }
        }
        let v = Tensor::parameter(gpu, visual, vshape)?;
        let t = match text.filter(|_| self.kind.uses_text()) {
            Some((t, shape)) => Tensor::parameter(gpu, t, shape)?,
            None => Tensor::zeros(gpu, &[b, d])?,
        };
        let loss = self.objective(&v, &t, None)?;
        loss.backward()?;
        let missing = || Error::Autograd("no gradient reached the embeddings".into());
        let out = BaselineEvaluation {
            loss: loss.item()?,
            grad_visual: v.grad().ok_or_else(missing)?.to_vec()?,
            grad_text: if self.kind.uses_text() {
                Some(t.grad().ok_or_else(missing)?.to_vec()?)
            } else {
                None
            },
        };
        let finite = |x: &[f32]| x.iter().all(|v| v.is_finite());
        if !out.loss.is_finite() || !finite(&out.grad_visual) || !out.grad_text.as_deref().is_none_or(finite)
        {
            return Err(Error::invalid(op, format!("the result is not finite (loss {})", out.loss)));
        }
        Ok(out)
    }
}

/// Frame k of each clip, [B, D] each.
fn frames(visual: &Tensor, b: usize, d: usize) -> Result<Vec<Tensor>> {
    (0..visual.shape()[1]).map(|k| visual.narrow(1, k, 1)?.reshape(&[b, d])).collect()
}

/// VIP's loss with values `scale sim(o, goal)` for the frames o_0, o_s, o_{s+1} [B, D] and the
/// goals [B, D] (shift k > 0 pairs clip i's goal with clip (i + k)'s o_s, o_{s+1}).
#[allow(clippy::too_many_arguments)]
fn vip_loss(
    o0: &Tensor,
    os: &Tensor,
    os1: &Tensor,
    goal: &Tensor,
    gamma: f32,
    negatives: usize,
    metric: Metric,
    scale: f32,
) -> Result<Tensor> {
    let shifts: Vec<usize> = (0..=negatives).collect();
    let v0 = pair_similarity(o0, goal, &[0], metric)?.scale(scale)?;
    let vs = pair_similarity(os, goal, &shifts, metric)?.scale(scale)?;
    let vn = pair_similarity(os1, goal, &shifts, metric)?.scale(scale)?;
    // -(r + gamma V(s') - V(s)) with the reward r = -1 of every non-goal frame.
    let x = vs.sub(&vn.scale(gamma)?)?.add_scalar(1.0)?;
    let mut loss = v0.mean_all()?.scale(-(1.0 - gamma))?.add(&log_mean_exp(&x.narrow(0, 0, 1)?, EPSILON)?)?;
    if negatives > 0 {
        loss = loss.add(&log_mean_exp(&x.narrow(0, 1, negatives)?, EPSILON)?)?;
    }
    Ok(loss)
}

/// Row i of the result is row (i + k) mod B of x [B, ..]: clip i's k-th negative.
fn roll(x: &Tensor, k: usize) -> Result<Tensor> {
    let b = x.shape()[0];
    let k = k % b;
    if k == 0 {
        return Ok(x.clone());
    }
    Tensor::cat(&[&x.narrow(0, k, b - k)?, &x.narrow(0, 0, k)?], 0)
}

/// Rows [candidates, B] -> [B, candidates] with the positive first, as [`contrast_rows`] takes them.
fn mean_contrast(candidates: &[&Tensor]) -> Result<Tensor> {
    let rows = Tensor::cat(candidates, 0)?.transpose(0, 1)?;
    contrast_rows(&rows, EPSILON)?.mean_all()
}

/// R3M's time-contrastive term on e = [o_0, o_g, o_s0, o_s1, o_s2]: o_s1 is nearer o_s2 than
/// o_s0 is, and o_s1 nearer o_s0 than o_s2 is, against N frames of other clips.
pub fn time_contrastive(e: &[Tensor], negatives: usize) -> Result<Tensor> {
    let (s0, s1, s2) = (&e[2], &e[3], &e[4]);
    let sim = |a: &Tensor, b: &Tensor| pair_similarity(a, b, &[0], Metric::NegL2);
    let (s02, s12, s01) = (sim(s2, s0)?, sim(s2, s1)?, sim(s1, s0)?);
    let shifts: Vec<usize> = (1..=negatives).collect();
    let (mut c1, mut c2) = (vec![&s12, &s02], vec![&s01, &s02]);
    // sim(x_i, x_{(i + k) mod B}) of each anchor with the same frame of other clips.
    let negs = if negatives > 0 {
        Some((
            pair_similarity(s2, s2, &shifts, Metric::NegL2)?,
            pair_similarity(s0, s0, &shifts, Metric::NegL2)?,
        ))
    } else {
        None
    };
    if let Some((n2, n0)) = &negs {
        c1.push(n2);
        c2.push(n0);
    }
    mean_contrast(&c1)?.add(&mean_contrast(&c2)?)?.scale(0.5)
}

/// R3M's language term: for each positive (o_0, o_g), (o_0, o_s1), (o_0, o_s2) of clip i, the
/// softmax over its reward, the hard negative's (o_0, o_0), (o_0, o_s0), (o_0, o_s1), and those
/// of N other clips' (o_0, same frame), all with instruction i; the mean of the three.
pub fn language_reward(e: &[Tensor], text: &Tensor, head: &RewardHead, negatives: usize) -> Result<Tensor> {
    let b = text.shape()[0];
    let (o0, og, s0, s1, s2) = (&e[0], &e[1], &e[2], &e[3], &e[4]);
    // (start, end) of every candidate, by positive: the positive, the hard negative, N others.
    let mut starts = Vec::new();
    let mut ends = Vec::new();
    for (pos, hard) in [(og, o0), (s1, s0), (s2, s1)] {
        starts.extend([o0.clone(), o0.clone()]);
        ends.extend([pos.clone(), hard.clone()]);
        for k in 1..=negatives {
            starts.push(roll(o0, k)?);
            ends.push(roll(pos, k)?);
        }
    }
    let count = starts.len();
    let texts: Vec<&Tensor> = vec![text; count];
    let input = Tensor::cat(
        &[
            &Tensor::cat(&starts.iter().collect::<Vec<_>>(), 0)?,
            &Tensor::cat(&ends.iter().collect::<Vec<_>>(), 0)?,
            &Tensor::cat(&texts, 0)?,
        ],
        1,
    )?;
    // [3 (2 + N) B] rewards -> [3, 2 + N, B] -> rows [3 B, 2 + N].
    let per = 2 + negatives;
    let r = head.forward(&input)?.reshape(&[3, per, b])?.permute(&[0, 2, 1])?.reshape(&[3 * b, per])?;
    contrast_rows(&r, EPSILON)?.mean_all()
}

/// R3M's language-reward head: `Linear(2 D + D_text, H), ReLU, (Linear(H, H), ReLU) x 3,
/// Linear(H, 1)`, on `[phi(o_0), phi(o_t), psi(l)]`, saved under [`HEAD_PREFIX`] as R3M names it.
pub struct RewardHead {
    layers: Vec<Linear>,
}

impl RewardHead {
    /// The head's tensors under their checkpoint names, initialised as PyTorch's `nn.Linear`
    /// (weights and biases uniform in +-1/sqrt(fan_in)), from `seed`.
    pub fn init(gpu: &Gpu, dim: usize, hidden: usize, seed: u64) -> Result<Vec<(String, Tensor)>> {
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        let mut out = Vec::new();
        for (i, (inputs, outputs)) in Self::widths(dim, hidden).into_iter().enumerate() {
            let bound = 1.0 / (inputs as f32).sqrt();
            let mut draw = |n: usize| (0..n).map(|_| rng.random_range(-bound..bound)).collect::<Vec<f32>>();
            let (w, b) = (draw(inputs * outputs), draw(outputs));
            let name = format!("{HEAD_PREFIX}.{}", HEAD_LAYERS[i]);
            out.push((format!("{name}.weight"), Tensor::parameter(gpu, &w, &[outputs, inputs])?));
            out.push((format!("{name}.bias"), Tensor::parameter(gpu, &b, &[outputs])?));
        }
        Ok(out)
    }

    /// (inputs, outputs) of each linear layer.
    fn widths(dim: usize, hidden: usize) -> [(usize, usize); 5] {
        [(3 * dim, hidden), (hidden, hidden), (hidden, hidden), (hidden, hidden), (hidden, 1)]
    }

    /// The head from named tensors (a model's, a checkpoint's): every layer must be there with
    /// the shapes of embedding width `dim`.
    pub fn from_tensors(tensors: &[(String, Tensor)], dim: usize) -> Result<Self> {
        let find = |name: &str| {
            tensors.iter().find(|(n, _)| n == name).map(|(_, t)| t.clone()).ok_or_else(|| {
                Error::invalid(
                    "r3m",
                    format!("the reward head has no '{name}' (R3M runs save it under {HEAD_PREFIX}.*)"),
                )
            })
        };
        let mut layers = Vec::new();
        for i in HEAD_LAYERS {
            let name = format!("{HEAD_PREFIX}.{i}");
            layers.push(Linear::new(
                &name,
                find(&format!("{name}.weight"))?,
                Some(find(&format!("{name}.bias"))?),
            )?);
        }
        let hidden = layers[0].out_features();
        for (layer, (inputs, outputs)) in layers.iter().zip(Self::widths(dim, hidden)) {
            if (layer.in_features(), layer.out_features()) != (inputs, outputs) {
                return Err(Error::shape(
                    "r3m",
                    format!(
                        "reward head layer takes {} -> {}, but embeddings of width {dim} need {inputs} -> {outputs}",
                        layer.in_features(),
                        layer.out_features()
                    ),
                ));
            }
        }
        Ok(RewardHead { layers })
    }

    /// Rewards `[M]` of inputs [M, 3 D].
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut h = x.clone();
        for (i, layer) in self.layers.iter().enumerate() {
            h = layer.forward(&h)?;
            if i + 1 < self.layers.len() {
                h = h.relu()?;
            }
        }
        h.reshape(&[x.shape()[0]])
    }
}

/// What a training run optimises: a DecisionNCE objective (or CLIP's), or a baseline.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Loss {
    Nce(Objective),
    Baseline(Baseline),
}

impl From<&Objective> for Loss {
    fn from(o: &Objective) -> Self {
        Loss::Nce(*o)
    }
}

impl From<Objective> for Loss {
    fn from(o: Objective) -> Self {
        Loss::Nce(o)
    }
}

impl Loss {
    /// The loss of a batch's embeddings: the objective's forward with the learned logit scale
    /// when one is given (DecisionNCE, CLIP), or the baseline's loss, whose R3M head is among
    /// `extra` (the model's [`ClipModel::extra`](crate::clip::ClipModel::extra) tensors).
    pub fn forward(
        &self,
        visual: &Tensor,
        text: &Tensor,
        log_scale: Option<&Tensor>,
        extra: &[(String, Tensor)],
    ) -> Result<Tensor> {
        match self {
            Loss::Nce(o) => Ok(o.forward_scaled(visual, text, log_scale)?.loss),
            Loss::Baseline(b) => {
                let head = match b.kind {
                    BaselineKind::R3m => Some(RewardHead::from_tensors(extra, visual.shape()[2])?),
                    _ => None,
                };
                b.loss(visual, text, head.as_ref())
            }
        }
    }
}

/// The names `--loss` accepts: the DecisionNCE variants and CLIP, then the baselines.
pub fn loss_names() -> Vec<&'static str> {
    let mut names: Vec<&str> = Variant::NAMES.iter().map(|(n, _)| *n).collect();
    names.extend(BaselineKind::ALL.iter().map(|k| k.name()));
    names
}

/// A `--loss` value: a [`Variant`] or a baseline's name.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LossName {
    Nce(Variant),
    Baseline(BaselineKind),
}

impl LossName {
    pub fn parse(s: &str) -> Result<Self> {
        if let Some(k) = BaselineKind::parse(s) {
            return Ok(LossName::Baseline(k));
        }
        Variant::parse(s).map(LossName::Nce).map_err(|_| {
            Error::invalid(
                "loss",
                format!("unknown loss '{}': expected one of {}", s.trim(), loss_names().join(", ")),
            )
        })
    }

    pub fn name(self) -> &'static str {
        match self {
            LossName::Nce(v) => v.name(),
            LossName::Baseline(k) => k.name(),
        }
    }
}

impl fmt::Display for LossName {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}
