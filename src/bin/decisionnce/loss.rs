//! `decisionnce loss`: the objective on embeddings from a file, with its gradients.

use clap::Args;
use decisionnce::decisionnce::baselines::DEFAULT_NEGATIVES;
use decisionnce::decisionnce::objective::cpu;
use decisionnce::decisionnce::{Baseline, BaselineKind, DEFAULT_LOGIT_SCALE, LossName, Objective};
use decisionnce::io::{TensorFile, refuse_overwrite_input, write_f32};
use decisionnce::{AdapterChoice, Error, Result};
use std::path::PathBuf;

#[derive(Args)]
pub struct LossArgs {
    /// safetensors file with `visual` [B, F, D] (frames in time order; vip: [B, 4, D] as o_0,
    /// o_g, o_s, o_s+1; liv: [B, 5, D], those and a frame of the clip's last 5%) and `text` [B, D]
    /// (not read by vip), both F32.
    #[arg(long)]
    input: PathBuf,
    /// decisionnce-p or p (potential), decisionnce-t or t (transition direction), clip (goal
    /// frame only), or the baselines vip and liv.
    #[arg(long, value_parser = LossName::parse)]
    variant: LossName,
    /// vip, liv: negatives from other clips; negative k = 1..N pairs clip i's goal with the
    /// (o_s, o_s+1) of clip (i + k) mod B.
    #[arg(long, default_value_t = DEFAULT_NEGATIVES)]
    negatives: usize,
    /// Multiplies the cosine similarities (1 / temperature).
    #[arg(long, default_value_t = DEFAULT_LOGIT_SCALE)]
    logit_scale: f32,
    /// Print how each frame enters the reward, recompute everything with the float64 CPU
    /// reference and fail when the device result differs beyond float32 rounding.
    #[arg(long)]
    frames_check: bool,
    /// Where to write `loss` [], `reward` [B, B], `grad_visual` [B, F, D], `grad_text` [B, D].
    #[arg(long)]
    out: PathBuf,
}

fn invalid(detail: String) -> Error {
    Error::Invalid { op: "loss", detail }
}

/// Values and shape of one tensor.
type Values = (Vec<f32>, Vec<usize>);

/// Rank and shape of the two inputs, checked before any device work.
fn read_inputs(args: &LossArgs) -> Result<(Objective, Values, Values)> {
    refuse_overwrite_input(&args.out, &[&args.input], "loss")?;
    let file = TensorFile::open(&args.input)?;
    let visual = file.f32("visual")?;
    let text = file.f32("text")?;
    let path = file.path();
    if visual.1.len() != 3 {
        return Err(invalid(format!("{path}: 'visual' must be [B, F, D], found shape {:?}", visual.1)));
    }
    if text.1.len() != 2 {
        return Err(invalid(format!("{path}: 'text' must be [B, D], found shape {:?}", text.1)));
    }
    let LossName::Nce(variant) = args.variant else {
        return Err(invalid(format!("{} is a baseline, not a DecisionNCE variant", args.variant)));
    };
    let obj = Objective::new(variant).with_frames(visual.1[1]).with_logit_scale(args.logit_scale);
    obj.check_shapes(&visual.1, &text.1).map_err(|e| invalid(format!("{path}: {e}")))?;
    let (b, f, d) = (visual.1[0], visual.1[1], visual.1[2]);
    obj.check_values(&visual.0, &text.0, b, f, d).map_err(|e| invalid(format!("{path}: {e}")))?;
    Ok((obj, visual, text))
}

fn frame_plan(obj: &Objective) -> String {
    let c = obj.combine();
    let what = if c.transitions { "transition" } else { "frame" };
    let parts: Vec<String> = (0..c.vectors(obj.frames))
        .map(|k| {
            let label = if c.transitions { format!("{}->{}", k, k + 1) } else { k.to_string() };
            format!("{what} {label}: {:+}", if c.used(k) { c.weight(k) } else { 0.0 })
        })
        .collect();
    parts.join(", ")
}

fn max_diff(got: &[f32], want: &[f64]) -> f64 {
    got.iter()
        .zip(want)
        .fold(0.0, |m, (&g, &w)| m.max(if g.is_finite() { (g as f64 - w).abs() } else { f64::INFINITY }))
}

pub fn run(choice: AdapterChoice, args: LossArgs) -> Result<()> {
    if let LossName::Baseline(kind) = args.variant {
        return run_baseline(choice, &args, kind);
    }
    let (obj, (visual, vshape), (text, tshape)) = read_inputs(&args)?;
    let gpu = crate::open_gpu(choice)?;
    let r = obj.evaluate(&gpu, (&visual, &vshape), (&text, &tshape))?;
    r.check(&obj).map_err(|e| invalid(format!("{}: {e}; nothing was written", args.input.display())))?;
    let (b, f, d) = r.dims;
    let (loss, reward, grad_visual, grad_text) = (vec![r.loss], r.reward, r.grad_visual, r.grad_text);
    let (scale, variant) = (obj.logit_scale.to_string(), obj.variant.to_string());
    write_f32(
        &args.out,
        &[
            ("loss", &[], &loss),
            ("reward", &[b, b], &reward),
            ("grad_visual", &vshape, &grad_visual),
            ("grad_text", &tshape, &grad_text),
        ],
        &[("variant", &variant), ("logit_scale", &scale), ("frames", &f.to_string())],
    )?;
    println!(
        "loss {:.6} ({variant}, B = {b}, F = {f}, D = {d}, logit scale {scale}) -> {}",
        loss[0],
        args.out.display()
    );
    if args.frames_check {
        println!("frames: {}", frame_plan(&obj));
        let r = cpu::objective(&obj, &visual, &text, b, f, d);
        let mut failed = Vec::new();
        for (name, got, want) in [
            ("loss", &loss, &vec![r.loss]),
            ("reward", &reward, &r.reward),
            ("grad_visual", &grad_visual, &r.grad_visual),
            ("grad_text", &grad_text, &r.grad_text),
        ] {
            let scale = want.iter().fold(0.0f64, |m, x| m.max(x.abs())).max(1e-3);
            let err = max_diff(got, want);
            // Float32 sums over D and B terms: allow a few units in the 4th decimal of the scale.
            let tol = 1e-4 * scale;
            let ok = err <= tol;
            println!(
                "  {name:<12} max |device - f64 reference| {err:.3e} (tolerance {tol:.3e}) {}",
                if ok { "ok" } else { "FAIL" }
            );
            if !ok {
                failed.push(name);
            }
        }
        if !failed.is_empty() {
            return Err(invalid(format!(
                "the device result differs from the f64 reference in {}",
                failed.join(", ")
            )));
        }
    }
    Ok(())
}

/// `loss --variant vip|liv`: the baseline's objective alone (no L1/L2 penalties) with
/// deterministic negatives; writes `loss`, `grad_visual` and, for liv, `grad_text`.
fn run_baseline(choice: AdapterChoice, args: &LossArgs, kind: BaselineKind) -> Result<()> {
    if kind == BaselineKind::R3m {
        return Err(invalid(
            "r3m's language term needs its reward head's weights, which an embedding file does not hold; \
             --variant takes vip or liv among the baselines"
                .into(),
        ));
    }
    refuse_overwrite_input(&args.out, &[&args.input], "loss")?;
    let baseline = Baseline { negatives: args.negatives, ..Baseline::official(kind) };
    baseline.validate().map_err(|e| invalid(e.to_string()))?;
    let file = TensorFile::open(&args.input)?;
    let path = file.path();
    let (visual, vshape) = file.f32("visual")?;
    let text = if kind.uses_text() { Some(file.f32("text")?) } else { None };
    let text_ref = text.as_ref().map(|(t, s)| (t.as_slice(), s.as_slice()));
    baseline.check_shapes(&vshape, text_ref.map(|t| t.1)).map_err(|e| invalid(format!("{path}: {e}")))?;
    let gpu = crate::open_gpu(choice)?;
    let r = baseline
        .evaluate(&gpu, (&visual, &vshape), text_ref)
        .map_err(|e| invalid(format!("{path}: {e}; nothing was written")))?;
    let loss = vec![r.loss];
    let mut tensors: Vec<(&str, &[usize], &[f32])> =
        vec![("loss", &[], &loss), ("grad_visual", &vshape, &r.grad_visual)];
    if let (Some(g), Some((_, tshape))) = (&r.grad_text, &text) {
        tensors.push(("grad_text", tshape, g));
    }
    let negatives = args.negatives.to_string();
    write_f32(
        &args.out,
        &tensors,
        &[("variant", kind.name()), ("negatives", &negatives), ("gamma", &baseline.gamma.to_string())],
    )?;
    let (b, f, d) = (vshape[0], vshape[1], vshape[2]);
    println!(
        "loss {:.6} ({kind}, B = {b}, F = {f}, D = {d}, {} negatives) -> {}",
        r.loss,
        args.negatives,
        args.out.display()
    );
    Ok(())
}
