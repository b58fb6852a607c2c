//! The baselines' objectives (VIP, LIV, R3M): PyTorch golden fixtures, finite differences,
//! gradient caching against the direct gradient, the penalties, shape errors.

use crate::common::*;
use decisionnce::decisionnce::baselines::{language_reward, time_contrastive};
use decisionnce::decisionnce::{Baseline, BaselineKind, Loss, RewardHead};
use decisionnce::io::TensorFile;
use decisionnce::train::gradcache::{self, Embeddings};
use decisionnce::{Tensor, no_grad, ops::MatmulOptions};

fn max_abs(v: &[f64]) -> f64 {
    v.iter().fold(0.0, |m, x| m.max(x.abs()))
}

fn assert_within(what: &str, got: &[f32], want: &[f64], atol: f64) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    for (i, (&g, &w)) in got.iter().zip(want).enumerate() {
        let err = (g as f64 - w).abs();
        assert!(err <= atol, "{what}: element {i} is {g} but should be {w} (|error| {err:.3e} > {atol:.3e})");
    }
}

fn head_of(file: &TensorFile) -> Vec<(String, Tensor)> {
    file.names()
        .into_iter()
        .filter(|n| n.starts_with("lang_rew."))
        .map(|n| {
            let (v, s) = file.f32(&n).unwrap();
            (n, Tensor::parameter(&gpu(), &v, &s).unwrap())
        })
        .collect()
}

#[test]
fn golden_fixtures_match_pytorch() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures");
    let mut seen = Vec::new();
    for kind in BaselineKind::ALL {
        for n in [0, 3] {
            let name = format!("baseline_{kind}_n{n}.safetensors");
            let file = TensorFile::open(dir.join(&name)).unwrap();
            assert_eq!(file.metadata("variant").as_deref(), Some(kind.name()), "{name}");
            let baseline = Baseline { negatives: n, ..Baseline::official(kind) };
            let (visual, vshape) = file.f32("visual").unwrap();
            let (text, tshape) = file.f32("text").unwrap();
            let v = Tensor::parameter(&gpu(), &visual, &vshape).unwrap();
            let t = Tensor::parameter(&gpu(), &text, &tshape).unwrap();
            let tensors = head_of(&file);
            let head =
                (kind == BaselineKind::R3m).then(|| RewardHead::from_tensors(&tensors, vshape[2]).unwrap());
            let loss = baseline.objective(&v, &t, head.as_ref()).unwrap();
            loss.backward().unwrap();
            let mut got =
                vec![("loss", loss.to_vec().unwrap()), ("grad_visual", v.grad().unwrap().to_vec().unwrap())];
            if kind.uses_text() {
                got.push(("grad_text", t.grad().unwrap().to_vec().unwrap()));
            } else {
                assert!(t.grad().is_none(), "{name}: VIP reads no text");
            }
            if let Some(head) = &head {
                let _ng = no_grad();
                let (b, d) = (vshape[0], vshape[2]);
                let frames: Vec<Tensor> =
                    (0..5).map(|k| v.narrow(1, k, 1).unwrap().reshape(&[b, d]).unwrap()).collect();
                got.push(("tcn_loss", time_contrastive(&frames, n).unwrap().to_vec().unwrap()));
                got.push(("language_loss", language_reward(&frames, &t, head, n).unwrap().to_vec().unwrap()));
            }
            for (key, value) in got {
                let (want, _) = file.f64(key).unwrap();
                let torch_err = file.f64(&format!("{key}_f32_error")).unwrap().0[0];
                // Within ten times PyTorch's own float32 error, or 1e-5 of the scale.
                let tol = (10.0 * torch_err).max(1e-5 * max_abs(&want).max(1e-3));
                assert_within(&format!("{name} {key}"), &value, &want, tol);
            }
            seen.push(name);
        }
    }
    assert_eq!(seen.len(), 6);
}

/// Host inputs (values, shape) and named tensors (an R3M head).
type Inputs = Vec<(Vec<f32>, Vec<usize>)>;
type Named = Vec<(String, Tensor)>;

/// visual [3, F, 4] and text [3, 4] for `kind`, and an R3M head of width 4.
fn small(kind: BaselineKind) -> (Inputs, Named) {
    let (b, f, d) = (3, kind.frames(), 4);
    let inputs =
        vec![(random(20, b * f * d, -1.0, 1.0), vec![b, f, d]), (random(21, b * d, -1.0, 1.0), vec![b, d])];
    (inputs, RewardHead::init(&gpu(), d, 4, 3).unwrap())
}

#[test]
fn objectives_backward_finite_differences() {
    for kind in BaselineKind::ALL {
        for n in [0, 2] {
            let baseline = Baseline { negatives: n, gamma: 0.9, ..Baseline::official(kind) };
            let (inputs, head) = small(kind);
            check_gradients(
                &format!("{kind} N={n}"),
                &inputs,
                &|t| Loss::Baseline(baseline).forward(&t[0], &t[1], None, &head),
                1e-2,
                2e-2,
            );
        }
    }
}

#[test]
fn gradient_caching_equals_the_direct_gradient() {
    let g = gpu();
    let (b, d_in, d) = (8usize, 6usize, 5usize);
    for kind in BaselineKind::ALL {
        let f = kind.frames();
        let frames = upload(&random(1, b * f * d_in, -1.0, 1.0), &[b * f, d_in]);
        let words = upload(&random(2, b * d_in, -1.0, 1.0), &[b, d_in]);
        let wv = Tensor::parameter(&g, &random(3, d * d_in, -0.5, 0.5), &[d, d_in]).unwrap();
        let wt = Tensor::parameter(&g, &random(4, d * d_in, -0.5, 0.5), &[d, d_in]).unwrap();
        let nt = MatmulOptions { trans_a: false, trans_b: true };
        let embed_rows = |rows: std::ops::Range<usize>| -> Embeddings {
            let m = rows.len();
            let x = frames.narrow(0, rows.start * f, m * f).unwrap();
            let visual = x.matmul_t(&wv, nt).unwrap().tanh().unwrap().reshape(&[m, f, d]).unwrap();
            let text = words.narrow(0, rows.start, m).unwrap().matmul_t(&wt, nt).unwrap().tanh().unwrap();
            Embeddings { visual, text }
        };
        let head = RewardHead::init(&g, d, 6, 9).unwrap();
        let loss = Loss::Baseline(Baseline::official(kind));
        let objective = |v: &Tensor, t: &Tensor| loss.forward(v, t, None, &head);
        let grads = || -> Vec<Vec<f32>> {
            let mut out = vec![wv.grad().unwrap().to_vec().unwrap()];
            if kind.uses_text() {
                out.push(wt.grad().unwrap().to_vec().unwrap());
            }
            out.extend(
                head.iter()
                    .filter(|_| kind == BaselineKind::R3m)
                    .map(|(_, t)| t.grad().unwrap().to_vec().unwrap()),
            );
            for t in [&wv, &wt].into_iter().chain(head.iter().map(|(_, t)| t)) {
                t.zero_grad();
            }
            out
        };
        let direct = embed_rows(0..b);
        let want_loss = objective(&direct.visual, &direct.text).unwrap();
        want_loss.backward().unwrap();
        let want_loss = want_loss.item().unwrap();
        let want = grads();
        let cached = gradcache::backward(4, |i| Ok(embed_rows(i * 2..(i + 1) * 2)), objective).unwrap();
        assert!(
            (cached.item().unwrap() - want_loss).abs() <= 1e-5 * want_loss.abs().max(1.0),
            "{kind}: loss"
        );
        for (i, (got, want)) in grads().iter().zip(&want).enumerate() {
            assert_close(&format!("{kind} gradient {i}"), got, want, 1e-6, 1e-3);
        }
    }
}

#[test]
fn penalties_are_the_weighted_mean_norms() {
    let _ng = no_grad();
    let x = random(30, 2 * 4 * 3, -1.0, 1.0);
    let v = upload(&x, &[2, 4, 3]);
    let b = Baseline { l1: 0.5, l2: 2.0, ..Baseline::official(BaselineKind::Vip) };
    let got = b.penalty(&v).unwrap().unwrap().item().unwrap();
    let rows: Vec<&[f32]> = x.chunks(3).collect();
    let l1 = rows.iter().map(|r| r.iter().map(|a| a.abs()).sum::<f32>()).sum::<f32>() / 8.0;
    let l2 = rows.iter().map(|r| r.iter().map(|a| a * a).sum::<f32>().sqrt()).sum::<f32>() / 8.0;
    assert_close("penalty", &[got], &[0.5 * l1 + 2.0 * l2], 1e-6, 1e-5);
    assert!(Baseline::official(BaselineKind::Liv).penalty(&v).unwrap().is_none());
}

#[test]
fn bad_shapes_and_settings_are_clear_errors() {
    let _ng = no_grad();
    let vip = Baseline::official(BaselineKind::Vip);
    let t = upload(&[0.5; 8], &[2, 4]);
    let err = vip.objective(&upload(&[0.5; 40], &[2, 5, 4]), &t, None).unwrap_err().to_string();
    assert!(err.contains("[B, 4, D]") && err.contains("[2, 5, 4]"), "{err}");
    let liv = Baseline::official(BaselineKind::Liv);
    let err = liv.objective(&upload(&[0.5; 30], &[2, 5, 3]), &t, None).unwrap_err().to_string();
    assert!(err.contains("text must be [B, D] = [2, 3]"), "{err}");
    let err = Baseline::official(BaselineKind::R3m)
        .objective(&upload(&[0.5; 40], &[2, 5, 4]), &t, None)
        .unwrap_err()
        .to_string();
    assert!(err.contains("reward head"), "{err}");
    let err = Baseline { gamma: 1.0, ..vip }.validate().unwrap_err().to_string();
    assert!(err.contains("--gamma"), "{err}");
    let err =
        RewardHead::from_tensors(&RewardHead::init(&gpu(), 3, 4, 0).unwrap(), 4).err().unwrap().to_string();
    assert!(err.contains("width 4"), "{err}");
}
