//! The DecisionNCE objective's kernels and the objective itself: CPU references on awkward shapes,
//! finite differences, aligned against shuffled batches, PyTorch golden fixtures, shape errors.

use crate::common::*;
use decisionnce::decisionnce::objective::cpu as objective_cpu;
use decisionnce::decisionnce::{Objective, Variant};
use decisionnce::io::TensorFile;
use decisionnce::ops::infonce::{
    Combine, cpu, normalize_combine, symmetric_cross_entropy, symmetric_cross_entropy_with,
};
use decisionnce::{Tensor, no_grad};

fn max_abs(v: &[f64]) -> f64 {
    v.iter().fold(0.0, |m, x| m.max(x.abs()))
}

/// max |got - want| <= atol, naming the worst element.
fn assert_within(what: &str, got: &[f32], want: &[f64], atol: f64) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    let (i, err) = got
        .iter()
        .zip(want)
        .map(|(&g, &w)| if g.is_finite() { (g as f64 - w).abs() } else { f64::INFINITY })
        .enumerate()
        .fold((0, 0.0), |best, (i, e)| if e > best.1 { (i, e) } else { best });
    assert!(
        err <= atol,
        "{what}: element {i} is {} but should be {} (|error| {err:.3e} > {atol:.3e})",
        got[i],
        want[i]
    );
}

fn combines(frames: usize) -> Vec<(String, Combine)> {
    let s = 100.0;
    let mut v = vec![
        (format!("p f{frames}"), Objective::new(Variant::P).with_frames(frames).combine()),
        (format!("clip f{frames}"), Objective::new(Variant::Clip).with_frames(frames).combine()),
        (format!("t f{frames}"), Objective::new(Variant::T).with_frames(frames).combine()),
    ];
    if frames < 2 {
        v.pop();
    }
    if frames % 2 == 1 {
        v.remove(0);
    }
    // A gap between the negative and positive vectors, and a plain normalisation with eps.
    if frames >= 3 {
        v.push((
            format!("gap f{frames}"),
            Combine { transitions: false, neg_end: 1, pos_begin: 2, eps: 0.0, scale: s },
        ));
    }
    v.push((format!("normalize eps f{frames}"), Combine::normalize(1e-3)));
    v
}

/// The largest |w| |g| / (|v| + eps) over all vectors: the size of the two terms whose difference
/// is the gradient (the projection off v cancels them exactly when D = 1), so float32 rounding
/// is relative to it, not to the result.
fn backward_terms(x: &[f64], g: &[f64], b: usize, f: usize, d: usize, c: &Combine) -> f64 {
    let mut worst = 0.0f64;
    for s in 0..b {
        let gmax = max_abs(&g[s * d..(s + 1) * d]);
        for k in (0..c.vectors(f)).filter(|&k| c.used(k)) {
            let v: Vec<f64> = (0..d)
                .map(|e| {
                    let fr = |q: usize| x[(s * f + q) * d + e];
                    if c.transitions { fr(k + 1) - fr(k) } else { fr(k) }
                })
                .collect();
            let n = v.iter().map(|a| a * a).sum::<f64>().sqrt();
            worst = worst.max(c.weight(k).abs() as f64 * gmax / (n + c.eps as f64));
        }
    }
    worst
}

#[test]
fn normalize_combine_matches_cpu_on_awkward_shapes() {
    let mut cases: Vec<(usize, usize, usize)> = Vec::new();
    for b in [1, 3, 17, 33, 257] {
        for d in [1, 5, 64] {
            cases.push((b, [2, 3, 4][(b + d) % 3], d));
        }
    }
    cases.extend([(3, 2, 1024), (2, 8, 1000), (1, 1, 7)]);
    for (b, f, d) in cases {
        for (name, c) in combines(f) {
            let seed = (b * 1000 + f * 100 + d) as u64;
            let x = random(seed, b * f * d, -1.0, 1.0);
            let g = random(seed + 1, b * d, -1.0, 1.0);
            let xt = Tensor::parameter(&gpu(), &x, &[b, f, d]).unwrap();
            let out = normalize_combine(&xt, c).unwrap();
            assert_eq!(out.shape(), &[b, d]);
            let (x64, g64) = (cpu::to_f64(&x), cpu::to_f64(&g));
            let want = cpu::combine(&x64, b, f, d, &c);
            let what = format!("{name} forward [{b}, {f}, {d}]");
            assert_within(&what, &out.to_vec().unwrap(), &want, 2e-6 * c.scale as f64 * f as f64);
            out.backward_with(&upload(&g, &[b, d])).unwrap();
            let want = cpu::combine_backward(&x64, &g64, b, f, d, &c);
            let what = format!("{name} backward [{b}, {f}, {d}]");
            let tol = 1e-5 * max_abs(&want).max(1.0) + 1e-6 * backward_terms(&x64, &g64, b, f, d, &c);
            assert_within(&what, &xt.grad().unwrap().to_vec().unwrap(), &want, tol);
        }
    }
}

#[test]
fn l2_normalize_rows() {
    let x = random(5, 4 * 3 * 33, -2.0, 2.0);
    let got = upload(&x, &[4, 3, 33]).l2_normalize(0.0).unwrap();
    assert_eq!(got.shape(), &[4, 3, 33]);
    let want = cpu::combine(&cpu::to_f64(&x), 12, 1, 33, &Combine::normalize(0.0));
    assert_within("l2_normalize", &got.to_vec().unwrap(), &want, 1e-6);
    let err = upload(&[1.0], &[1]).reshape(&[]).unwrap().l2_normalize(0.0).unwrap_err().to_string();
    assert!(err.contains("scalar"), "{err}");
}

#[test]
fn symmetric_cross_entropy_matches_cpu_on_awkward_shapes() {
    // Plain, and with the reversed segments as negatives.
    for reversed in [false, true] {
        for b in [1, 3, 17, 33, 257] {
            let l = random(b as u64 + 100 * reversed as u64, b * b, -50.0, 50.0);
            let lt = Tensor::parameter(&gpu(), &l, &[b, b]).unwrap();
            let loss = symmetric_cross_entropy_with(&lt, reversed).unwrap();
            assert_eq!(loss.shape(), &[1]);
            let (want, grad) = cpu::symmetric_cross_entropy_with(&cpu::to_f64(&l), b, reversed);
            let case = format!("ce B={b} reversed={reversed}");
            assert_within(&case, &loss.to_vec().unwrap(), &[want], 1e-5 * want.abs().max(1.0));
            loss.backward_with(&upload(&[0.7], &[1])).unwrap();
            let grad: Vec<f64> = grad.iter().map(|g| 0.7 * g).collect();
            assert_within(&format!("{case} grad"), &lt.grad().unwrap().to_vec().unwrap(), &grad, 1e-6);
        }
    }
    // The plain entry point is the unreversed one.
    let l = random(5, 9, -3.0, 3.0);
    let plain = symmetric_cross_entropy(&upload(&l, &[3, 3])).unwrap().item().unwrap();
    let with = symmetric_cross_entropy_with(&upload(&l, &[3, 3]), false).unwrap().item().unwrap();
    assert_eq!(plain, with);
}

#[test]
fn reversed_negatives_add_the_negated_column_to_each_instruction_softmax() {
    // B = 2 by hand: column j's cross-entropy runs over L_0j, L_1j, -L_0j, -L_1j.
    let l = [2.0f64, -1.0, 0.5, 3.0];
    let lse = |v: &[f64]| v.iter().map(|x| x.exp()).sum::<f64>().ln();
    let rows = lse(&[l[0], l[1]]) - l[0] + lse(&[l[2], l[3]]) - l[3];
    let cols = lse(&[l[0], l[2], -l[0], -l[2]]) - l[0] + lse(&[l[1], l[3], -l[1], -l[3]]) - l[3];
    let want = (rows + cols) / 4.0;
    let (got, _) = cpu::symmetric_cross_entropy_with(&l, 2, true);
    assert!((got - want).abs() < 1e-12, "{got} against {want}");
    let lf: Vec<f32> = l.iter().map(|&v| v as f32).collect();
    let dev = symmetric_cross_entropy_with(&upload(&lf, &[2, 2]), true).unwrap().item().unwrap();
    assert!((dev as f64 - want).abs() < 1e-5, "{dev} against {want}");
    // And it is larger than the plain loss: the reversed segments only add negatives.
    assert!(want > cpu::symmetric_cross_entropy(&l, 2).0);
}

#[test]
fn symmetric_cross_entropy_at_batch_4096() {
    let b = 4096;
    let l = random(4096, b * b, -100.0, 100.0);
    let lt = Tensor::parameter(&gpu(), &l, &[b, b]).unwrap();
    let loss = symmetric_cross_entropy(&lt).unwrap();
    loss.backward().unwrap();
    let (want, grad) = cpu::symmetric_cross_entropy(&cpu::to_f64(&l), b);
    assert_within("ce loss B=4096", &loss.to_vec().unwrap(), &[want], 1e-5 * want.abs());
    assert_within("ce grad B=4096", &lt.grad().unwrap().to_vec().unwrap(), &grad, 1e-7);
}

#[test]
fn normalization_and_combine_backward_finite_differences() {
    for eps in [0.0, 1e-6] {
        check_gradients(
            &format!("l2_normalize eps {eps}"),
            &[(random(11, 15, -1.0, 1.0), vec![3, 5])],
            &|t| t[0].l2_normalize(eps),
            1e-2,
            1e-2,
        );
    }
    // D = 8 runs the vec4 program, D = 5 the scalar one.
    for (f, d) in [(3, 5), (4, 5), (3, 8), (4, 8)] {
        for (name, c) in combines(f) {
            // Unit weights keep the finite differences of the float32 forward accurate.
            let c = Combine { scale: 1.0, ..c };
            check_gradients(
                &format!("{name} D={d}"),
                &[(random(12, 2 * f * d, -1.0, 1.0), vec![2, f, d])],
                &|t| normalize_combine(&t[0], c),
                1e-2,
                1e-2,
            );
        }
    }
}

#[test]
fn cross_entropy_backward_finite_differences() {
    check_gradients(
        "symmetric_cross_entropy",
        &[(random(13, 25, -3.0, 3.0), vec![5, 5])],
        &|t| symmetric_cross_entropy(&t[0]),
        1e-2,
        1e-2,
    );
    check_gradients(
        "symmetric_cross_entropy reversed",
        &[(random(14, 36, -3.0, 3.0), vec![6, 6])],
        &|t| symmetric_cross_entropy_with(&t[0], true),
        1e-2,
        1e-2,
    );
}

#[test]
fn objective_backward_finite_differences() {
    for (variant, frames) in [
        (Variant::P, 2),
        (Variant::P, 4),
        (Variant::T, 2),
        (Variant::T, 3),
        (Variant::T, 4),
        (Variant::Clip, 2),
    ] {
        let obj = Objective::new(variant).with_frames(frames).with_logit_scale(4.0);
        // D = 8 for the vec4 program on the 4-frame cases.
        let (b, d) = (3, if frames == 4 { 8 } else { 5 });
        check_gradients(
            &format!("objective {variant} F={frames}"),
            &[
                (random(14, b * frames * d, -1.0, 1.0), vec![b, frames, d]),
                (random(15, b * d, -1.0, 1.0), vec![b, d]),
            ],
            &|t| obj.forward(&t[0], &t[1]).map(|o| o.loss),
            1e-2,
            2e-2,
        );
    }
}

#[test]
fn a_reversed_segment_has_the_negated_reward_so_reversed_negatives_are_its_segments() {
    // What the reversed-negatives loss assumes: P's and T's reward of a segment played backwards
    // is minus its reward, and the loss with reversed negatives equals the CPU objective's.
    let (b, d) = (5, 7);
    for (variant, frames) in [(Variant::P, 2), (Variant::P, 4), (Variant::T, 2), (Variant::T, 3)] {
        let obj = Objective::new(variant).with_frames(frames).with_logit_scale(3.0);
        let v = random(31, b * frames * d, -1.0, 1.0);
        let t = random(32, b * d, -1.0, 1.0);
        let mut back = v.clone();
        for i in 0..b {
            for f in 0..frames {
                let (src, dst) = ((i * frames + f) * d, (i * frames + frames - 1 - f) * d);
                back[dst..dst + d].copy_from_slice(&v[src..src + d]);
            }
        }
        let r = obj.reward(&upload(&v, &[b, frames, d]), &upload(&t, &[b, d])).unwrap().to_vec().unwrap();
        let rb = obj.reward(&upload(&back, &[b, frames, d]), &upload(&t, &[b, d])).unwrap().to_vec().unwrap();
        let negated: Vec<f64> = r.iter().map(|&x| -x as f64).collect();
        assert_within(&format!("{variant} F={frames} reversed reward"), &rb, &negated, 1e-5);
        let rev = obj.with_reversed_negatives(true);
        let got =
            rev.forward(&upload(&v, &[b, frames, d]), &upload(&t, &[b, d])).unwrap().loss.item().unwrap();
        let want = objective_cpu::objective(&rev, &v, &t, b, frames, d).loss;
        assert!((got as f64 - want).abs() < 1e-5 * want.abs().max(1.0), "{variant}: {got} against {want}");
    }
    assert!(Objective::new(Variant::Clip).with_reversed_negatives(true).validate().is_err());
}

#[test]
fn the_auxiliary_clip_loss_adds_the_weighted_goal_frame_loss() {
    let (b, f, d) = (6, 3, 5);
    let v = random(41, b * f * d, -1.0, 1.0);
    let t = random(42, b * d, -1.0, 1.0);
    let t_only = Objective::new(Variant::T).with_frames(f).with_logit_scale(7.0);
    let clip = Objective::new(Variant::Clip).with_frames(f).with_logit_scale(7.0);
    let both = t_only.with_aux_clip(0.3);
    let loss = |o: &Objective| {
        o.forward(&upload(&v, &[b, f, d]), &upload(&t, &[b, d])).unwrap().loss.item().unwrap()
    };
    let want = loss(&t_only) + 0.3 * loss(&clip);
    assert!((loss(&both) - want).abs() < 1e-5, "{} against {want}", loss(&both));
    // The float64 reference, loss and both gradients.
    let ev = both.evaluate(&gpu(), (&v, &[b, f, d]), (&t, &[b, d])).unwrap();
    let r = objective_cpu::objective(&both, &v, &t, b, f, d);
    assert!((ev.loss as f64 - r.loss).abs() < 1e-5 * r.loss.abs().max(1.0));
    assert_within("aux grad visual", &ev.grad_visual, &r.grad_visual, 1e-5);
    assert_within("aux grad text", &ev.grad_text, &r.grad_text, 1e-5);
    // The learned scale multiplies both rewards.
    let scaled = both.with_logit_scale(1.0);
    let log_scale = Tensor::parameter(&gpu(), &[7.0f32.ln()], &[]).unwrap();
    let got = scaled
        .forward_scaled(&upload(&v, &[b, f, d]), &upload(&t, &[b, d]), Some(&log_scale))
        .unwrap()
        .loss
        .item()
        .unwrap();
    assert!((got - want).abs() < 1e-4, "{got} against {want}");
    check_gradients(
        "objective t + aux clip",
        &[(random(43, 3 * 2 * 5, -1.0, 1.0), vec![3, 2, 5]), (random(44, 3 * 5, -1.0, 1.0), vec![3, 5])],
        &|x| {
            Objective::new(Variant::T)
                .with_logit_scale(4.0)
                .with_aux_clip(0.5)
                .forward(&x[0], &x[1])
                .map(|o| o.loss)
        },
        1e-2,
        2e-2,
    );
    assert!(clip.with_aux_clip(0.5).validate().is_err());
    assert!(t_only.with_aux_clip(-1.0).validate().is_err());
}

/// Text i is basis vector i; each segment moves exactly along (T) or towards (P, CLIP) its text.
fn aligned_batch(variant: Variant, b: usize, frames: usize, d: usize) -> (Vec<f32>, Vec<f32>) {
    let noise = random(21, b * frames * d, -1.0, 1.0);
    let mut text = vec![0.0; b * d];
    let mut visual = vec![0.0; b * frames * d];
    for i in 0..b {
        text[i * d + i] = 1.0 + i as f32;
        for f in 0..frames {
            let v = &mut visual[(i * frames + f) * d..(i * frames + f + 1) * d];
            match variant {
                // Start on the opposite pole of the instruction, end on it.
                Variant::P => v[i] = if f < frames / 2 { -1.0 } else { 1.0 },
                // Any start; every step goes along the instruction.
                Variant::T => {
                    v.copy_from_slice(&noise[(i * frames) * d..(i * frames + 1) * d]);
                    v[i] += 2.0 * f as f32;
                }
                Variant::Clip => v[i] = 1.0,
            }
        }
    }
    (visual, text)
}

#[test]
fn aligned_batch_has_near_zero_loss_and_shuffled_does_not() {
    let (b, d) = (8, 32);
    for (variant, frames) in
        [(Variant::P, 2), (Variant::P, 4), (Variant::T, 2), (Variant::T, 4), (Variant::Clip, 2)]
    {
        let obj = Objective::new(variant).with_frames(frames);
        let (visual, text) = aligned_batch(variant, b, frames, d);
        let _ng = no_grad();
        let v = upload(&visual, &[b, frames, d]);
        let aligned = obj.forward(&v, &upload(&text, &[b, d])).unwrap().loss.item().unwrap();
        assert!(aligned < 1e-4, "{variant} F={frames}: aligned loss {aligned}");
        // Each segment paired with the next segment's instruction.
        let mut shuffled = text.clone();
        shuffled.rotate_left(d);
        let loss = obj.forward(&v, &upload(&shuffled, &[b, d])).unwrap().loss.item().unwrap();
        assert!(loss > 50.0, "{variant} F={frames}: shuffled loss {loss}");
    }
}

#[test]
fn objective_matches_cpu_at_batch_4096() {
    let (b, f, d) = (4096, 2, 8);
    let obj = Objective::new(Variant::T);
    let visual = random(31, b * f * d, -1.0, 1.0);
    let text = random(32, b * d, -1.0, 1.0);
    let v = Tensor::parameter(&gpu(), &visual, &[b, f, d]).unwrap();
    let t = Tensor::parameter(&gpu(), &text, &[b, d]).unwrap();
    let out = obj.forward(&v, &t).unwrap();
    out.loss.backward().unwrap();
    let want = objective_cpu::objective(&obj, &visual, &text, b, f, d);
    assert_within("loss B=4096", &out.loss.to_vec().unwrap(), &[want.loss], 1e-5 * want.loss.abs());
    assert_within("reward B=4096", &out.reward.to_vec().unwrap(), &want.reward, 1e-4);
    let gv = v.grad().unwrap().to_vec().unwrap();
    assert_within("grad visual B=4096", &gv, &want.grad_visual, 1e-6 * max_abs(&want.grad_visual).max(1.0));
    let gt = t.grad().unwrap().to_vec().unwrap();
    assert_within("grad text B=4096", &gt, &want.grad_text, 1e-6 * max_abs(&want.grad_text).max(1.0));
}

fn fixtures() -> Vec<std::path::PathBuf> {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures");
    let mut files: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| {
            let name = p.file_name().unwrap().to_string_lossy();
            name.starts_with("objective_") && name.ends_with(".safetensors")
        })
        .collect();
    files.sort();
    files
}

#[test]
fn golden_fixtures_match_pytorch() {
    let files = fixtures();
    assert!(files.len() >= 5, "expected the objective fixtures in tests/fixtures, found {files:?}");
    let mut seen = std::collections::HashSet::new();
    for path in files {
        let file = TensorFile::open(&path).unwrap();
        let name = path.file_name().unwrap().to_string_lossy().to_string();
        let meta = |k: &str| file.metadata(k).unwrap_or_else(|| panic!("{name}: no metadata '{k}'"));
        let variant = Variant::parse(&meta("variant")).unwrap();
        let frames: usize = meta("frames").parse().unwrap();
        let scale: f32 = meta("logit_scale").parse().unwrap();
        seen.insert((variant, frames));
        let obj = Objective::new(variant).with_frames(frames).with_logit_scale(scale);
        let (visual, vshape) = file.f32("visual").unwrap();
        let (text, tshape) = file.f32("text").unwrap();
        let (b, f, d) = obj.check_shapes(&vshape, &tshape).unwrap();
        let v = Tensor::parameter(&gpu(), &visual, &vshape).unwrap();
        let t = Tensor::parameter(&gpu(), &text, &tshape).unwrap();
        let out = obj.forward(&v, &t).unwrap();
        out.loss.backward().unwrap();
        let reference = objective_cpu::objective(&obj, &visual, &text, b, f, d);
        let got = [
            ("loss", out.loss.to_vec().unwrap(), vec![reference.loss]),
            ("reward", out.reward.to_vec().unwrap(), reference.reward),
            ("grad_visual", v.grad().unwrap().to_vec().unwrap(), reference.grad_visual),
            ("grad_text", t.grad().unwrap().to_vec().unwrap(), reference.grad_text),
        ];
        for (key, gpu_value, cpu_value) in got {
            let (want, _) = file.f64(key).unwrap();
            let torch_err = file.f64(&format!("{key}_f32_error")).unwrap().0[0];
            // The f64 reference follows PyTorch's float64 result to rounding.
            let exact = 1e-9 * max_abs(&want).max(1.0);
            let cpu32: Vec<f32> = cpu_value.iter().map(|&x| x as f32).collect();
            assert_within(
                &format!("{name} {key} (CPU f64 reference)"),
                &cpu32,
                &want,
                exact + 1e-6 * max_abs(&want),
            );
            let max_diff = cpu_value.iter().zip(&want).fold(0.0f64, |m, (a, b)| m.max((a - b).abs()));
            assert!(max_diff <= exact, "{name} {key}: CPU reference off by {max_diff:.3e}");
            // The device result: within ten times PyTorch's own float32 error, or 1e-5 of the scale.
            let tol = (10.0 * torch_err).max(1e-5 * max_abs(&want).max(1e-3));
            assert_within(&format!("{name} {key} (device)"), &gpu_value, &want, tol);
        }
    }
    for case in [(Variant::P, 2), (Variant::P, 4), (Variant::T, 2), (Variant::T, 4), (Variant::Clip, 2)] {
        assert!(seen.contains(&case), "no fixture for {case:?}");
    }
}

fn error_of(r: decisionnce::Result<impl Sized>) -> String {
    match r {
        Ok(_) => panic!("expected an error"),
        Err(e) => e.to_string(),
    }
}

#[test]
fn bad_shapes_are_clear_errors() {
    let obj = Objective::new(Variant::T);
    let v = upload(&[0.5; 24], &[3, 2, 4]);
    let t = upload(&[0.5; 12], &[3, 4]);
    let cases: Vec<(String, &str)> = vec![
        (error_of(obj.forward(&upload(&[0.5; 24], &[6, 4]), &t)), "visual must be [B, F, D]"),
        (error_of(obj.forward(&v, &upload(&[0.5; 12], &[3, 4, 1]))), "text must be [B, D]"),
        (error_of(obj.forward(&v, &upload(&[0.5; 16], &[4, 4]))), "batch sizes differ"),
        (error_of(obj.forward(&v, &upload(&[0.5; 15], &[3, 5]))), "embedding widths differ"),
        (error_of(obj.with_frames(4).forward(&v, &t)), "expected 4 frames"),
        (error_of(Objective::new(Variant::P).with_frames(3).validate()), "even number of frames"),
        (error_of(obj.with_frames(1).validate()), "at least 2 frames"),
        (error_of(obj.with_frames(100).validate()), "at most 64"),
        (error_of(obj.with_logit_scale(0.0).validate()), "logit scale"),
        (error_of(obj.with_logit_scale(f32::NAN).validate()), "logit scale"),
        (error_of(Variant::parse("q")), "expected one of decisionnce-t, t, decisionnce-p, p, clip"),
        (error_of(symmetric_cross_entropy(&upload(&[0.0; 6], &[2, 3]))), "square"),
        (error_of(symmetric_cross_entropy(&upload(&[0.0; 4], &[4]))), "square"),
        (error_of(normalize_combine(&t, Combine::normalize(0.0))), "[segments, frames, dim]"),
        (
            error_of(normalize_combine(
                &v,
                Combine { transitions: false, neg_end: 2, pos_begin: 1, eps: 0.0, scale: 1.0 },
            )),
            "neg_end <= pos_begin",
        ),
        (
            error_of(normalize_combine(
                &upload(&[0.5; 4], &[4, 1, 1]),
                Combine { transitions: true, ..Combine::normalize(0.0) },
            )),
            "no transition",
        ),
    ];
    for (message, wanted) in cases {
        assert!(message.contains(wanted), "error '{message}' should mention '{wanted}'");
    }
    // Clip accepts a single frame: the goal.
    assert!(Objective::new(Variant::Clip).with_frames(1).validate().is_ok());
}

#[test]
fn variant_names_are_exactly_the_accepted_ones() {
    let message = error_of(Variant::parse("foo"));
    let listed = message.split("expected one of ").nth(1).unwrap_or_else(|| panic!("{message}"));
    let listed: Vec<&str> = listed.split(", ").collect();
    let accepted: Vec<&str> = Variant::NAMES.iter().map(|(n, _)| *n).collect();
    assert_eq!(listed, accepted, "{message}");
    for (name, variant) in Variant::NAMES {
        assert_eq!(Variant::parse(name).unwrap(), variant, "{name}");
        assert_eq!(Variant::parse(&name.to_uppercase()).unwrap(), variant, "{name}");
    }
    for name in ["decisionnce-t", "decisionnce-p", "t", "p", "clip"] {
        assert!(accepted.contains(&name), "{name} is accepted by the train and loss commands");
    }
}

/// Inputs scaled by 1e30 overflow a plain f32 sum of squares and by 1e-30 underflow it; the
/// scale-safe norms give the float64 reference's answer for both (for P and Clip that is the
/// unscaled loss; for T at 1e-30 the official 1e-6 on each transition norm dominates).
#[test]
fn scaled_inputs_give_the_float64_answer() {
    let b = 8;
    for d in [5, 8] {
        for (variant, frames) in
            [(Variant::P, 2), (Variant::P, 4), (Variant::T, 2), (Variant::T, 3), (Variant::Clip, 2)]
        {
            let obj = Objective::new(variant).with_frames(frames).with_logit_scale(20.0);
            let visual = random(41 + d as u64, b * frames * d, -1.0, 1.0);
            let text = random(42 + d as u64, b * d, -1.0, 1.0);
            for scale in [1e30f32, 1e-30, 3e38 / 2.0, 1e-37] {
                let what = format!("{variant} F={frames} D={d} x{scale:e}");
                let sv: Vec<f32> = visual.iter().map(|x| x * scale).collect();
                let st: Vec<f32> = text.iter().map(|x| x * scale).collect();
                let v = Tensor::parameter(&gpu(), &sv, &[b, frames, d]).unwrap();
                let t = Tensor::parameter(&gpu(), &st, &[b, d]).unwrap();
                let out = obj.forward(&v, &t).unwrap();
                out.loss.backward().unwrap();
                let want = objective_cpu::objective(&obj, &sv, &st, b, frames, d);
                assert!(want.loss.is_finite(), "{what}: reference loss {}", want.loss);
                assert_within(
                    &format!("{what} loss"),
                    &out.loss.to_vec().unwrap(),
                    &[want.loss],
                    1e-4 * want.loss.max(1.0),
                );
                assert_within(
                    &format!("{what} reward"),
                    &out.reward.to_vec().unwrap(),
                    &want.reward,
                    2e-4 * max_abs(&want.reward).max(1.0),
                );
                let gv = v.grad().unwrap().to_vec().unwrap();
                assert_within(
                    &format!("{what} grad visual"),
                    &gv,
                    &want.grad_visual,
                    1e-4 * max_abs(&want.grad_visual),
                );
                let gt = t.grad().unwrap().to_vec().unwrap();
                assert_within(
                    &format!("{what} grad text"),
                    &gt,
                    &want.grad_text,
                    1e-4 * max_abs(&want.grad_text),
                );
                if variant != Variant::T {
                    let unscaled = objective_cpu::objective(&obj, &visual, &text, b, frames, d).loss;
                    assert!(
                        (want.loss - unscaled).abs() < 1e-6 * unscaled,
                        "{what}: {} vs {unscaled}",
                        want.loss
                    );
                }
            }
        }
    }
}

#[test]
fn non_finite_and_zero_rows_are_named() {
    let (b, f, d) = (3, 2, 4);
    let visual = random(51, b * f * d, -1.0, 1.0);
    let text = random(52, b * d, -1.0, 1.0);
    let p = Objective::new(Variant::P);
    let t = Objective::new(Variant::T);
    let clip = Objective::new(Variant::Clip);
    assert!(p.check_values(&visual, &text, b, f, d).is_ok());
    let with = |values: &[f32], at: usize, len: usize, x: f32| {
        let mut v = values.to_vec();
        v[at..at + len].iter_mut().for_each(|e| *e = x);
        v
    };
    let cases = [
        (
            p,
            with(&visual, 3 * d + 2, 1, f32::NAN),
            text.clone(),
            "visual row 3 (segment 1, frame 1) holds NaN",
        ),
        (t, with(&visual, 0, 1, f32::INFINITY), text.clone(), "visual row 0 (segment 0, frame 0) holds inf"),
        (t, visual.clone(), with(&text, 2 * d + 1, 1, f32::NEG_INFINITY), "text row 2 holds -inf"),
        (t, visual.clone(), with(&text, 2 * d, d, 0.0), "text row 2 is all zero"),
        (p, with(&visual, 4 * d, d, 0.0), text.clone(), "visual row 4 (segment 2, frame 0) is all zero"),
        (clip, with(&visual, 5 * d, d, 0.0), text.clone(), "visual row 5 (segment 2, frame 1) is all zero"),
    ];
    for (obj, v, tx, wanted) in cases {
        let message = error_of(obj.check_values(&v, &tx, b, f, d));
        assert!(message.contains(wanted), "{}: '{message}' should say '{wanted}'", obj.variant);
    }
    // Zero frames that are never divided by their plain norm are fine: T's transitions carry an
    // eps, and Clip reads only the goal frame.
    assert!(t.check_values(&with(&visual, 0, 2 * d, 0.0), &text, b, f, d).is_ok());
    assert!(clip.check_values(&with(&visual, 0, d, 0.0), &text, b, f, d).is_ok());
    // Many problems: the first few and a count.
    let message = error_of(p.check_values(&vec![f32::NAN; b * f * d], &text, b, f, d));
    assert!(message.contains("and 1 more"), "{message}");
    // The result check names rows too.
    let reward = with(&[0.0; 9], 4, 1, f32::NAN);
    let message = error_of(p.check_result(f32::NAN, &reward, &visual, &text, (b, f, d)));
    assert!(
        message.contains("the loss is NaN") && message.contains("reward row 1 (segment 1) holds NaN"),
        "{message}"
    );
    assert!(p.check_result(1.0, &[0.0; 9], &visual, &text, (b, f, d)).is_ok());
}

/// The official semantics on the device: an all-zero text row has no direction and makes the
/// loss NaN (what `check_values` refuses up front); a zero transition in T contributes 0.
#[test]
fn zero_rows_on_the_device_follow_the_official_division() {
    let (b, f, d) = (3, 2, 8);
    let visual = random(53, b * f * d, -1.0, 1.0);
    let mut text = random(54, b * d, -1.0, 1.0);
    let _ng = no_grad();
    let obj = Objective::new(Variant::T);
    let mut still = visual.clone();
    still.copy_within(0..d, d);
    let loss =
        obj.forward(&upload(&still, &[b, f, d]), &upload(&text, &[b, d])).unwrap().loss.item().unwrap();
    let want = objective_cpu::objective(&obj, &still, &text, b, f, d).loss;
    assert!((loss as f64 - want).abs() < 1e-4 * want, "{loss} vs {want}");
    text[d..2 * d].iter_mut().for_each(|x| *x = 0.0);
    let loss =
        obj.forward(&upload(&visual, &[b, f, d]), &upload(&text, &[b, d])).unwrap().loss.item().unwrap();
    assert!(loss.is_nan(), "{loss}");
    // One kernel call: a zero row next to a normal one, with and without eps (both programs).
    for d in [5, 8] {
        let mut x = random(55, 2 * d, -1.0, 1.0);
        x[..d].iter_mut().for_each(|v| *v = 0.0);
        let with_eps = upload(&x, &[2, 1, d]).l2_normalize(1e-3).unwrap().to_vec().unwrap();
        assert!(with_eps[..d].iter().all(|&v| v == 0.0), "{with_eps:?}");
        let want = cpu::combine(&cpu::to_f64(&x), 2, 1, d, &Combine::normalize(1e-3));
        assert_within("normal row next to a zero row", &with_eps[d..], &want[d..], 1e-6);
        let plain = upload(&x, &[2, 1, d]).l2_normalize(0.0).unwrap().to_vec().unwrap();
        assert!(
            plain[..d].iter().all(|v| v.is_nan()) && plain[d..].iter().all(|v| v.is_finite()),
            "{plain:?}"
        );
    }
}

#[test]
fn a_learned_logit_scale_gets_its_gradient_and_is_clamped_at_100() {
    let (b, f, d) = (4, 2, 6);
    let (visual, text) = (random(31, b * f * d, -1.0, 1.0), random(32, b * d, -1.0, 1.0));
    let loss_at = |s: f64| {
        let obj = Objective::new(Variant::T).with_logit_scale(s as f32);
        objective_cpu::objective(&obj, &visual, &text, b, f, d).loss
    };
    let plain = Objective::new(Variant::T).with_logit_scale(1.0);
    for (log_scale, scale) in [(10f32.ln(), 10.0f64), (200f32.ln(), 100.0)] {
        let p = Tensor::parameter(&gpu(), &[log_scale], &[]).unwrap();
        let (v, t) = (upload(&visual, &[b, f, d]), upload(&text, &[b, d]));
        let out = plain.forward_scaled(&v, &t, Some(&p)).unwrap();
        let loss = out.loss.item().unwrap() as f64;
        assert!((loss - loss_at(scale)).abs() < 1e-4, "scale {scale}: loss {loss} vs {}", loss_at(scale));
        out.loss.backward().unwrap();
        let grad = p.grad().map_or(0.0, |g| g.item().unwrap()) as f64;
        // d loss / d ln s = s dL/ds below the clamp; nothing reaches the parameter at it.
        let h = 1e-3;
        let want = if scale < 100.0 {
            (loss_at(scale * (1.0 + h)) - loss_at(scale * (1.0 - h))) / (2.0 * h)
        } else {
            0.0
        };
        if scale < 100.0 {
            assert!(want.abs() > 1e-2, "the check needs a gradient: {want}");
        }
        assert!((grad - want).abs() < 1e-3 + 1e-2 * want.abs(), "scale {scale}: gradient {grad} vs {want}");
    }
    // The scale itself, below and above the clamp.
    let scales: Vec<f32> = [3.0f32, 4.7]
        .iter()
        .map(|&x| decisionnce::decisionnce::learned_scale(&upload(&[x], &[])).unwrap().item().unwrap())
        .collect();
    assert!((scales[0] - 3.0f32.exp()).abs() < 1e-4 && scales[1] == 100.0, "{scales:?}");
    let wrong = Tensor::parameter(&gpu(), &[1.0, 2.0], &[2]).unwrap();
    let err = plain.forward_scaled(&upload(&visual, &[b, f, d]), &upload(&text, &[b, d]), Some(&wrong));
    assert!(err.is_err_and(|e| e.to_string().contains("one number")));
}
