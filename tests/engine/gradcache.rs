//! Gradient caching gives the direct full-batch gradient (no batch-coupled layers here).

use crate::common::*;
use decisionnce::decisionnce::{Objective, Variant};
use decisionnce::train::gradcache::{self, Embeddings};
use decisionnce::{Tensor, ops::MatmulOptions};

#[test]
fn micro_batches_of_8_and_one_of_64_give_the_full_batch_64_gradient() {
    let g = gpu();
    let (b, f, d_in, d) = (64usize, 2usize, 12usize, 8usize);
    let frames = upload(&random(1, b * f * d_in, -1.0, 1.0), &[b * f, d_in]);
    let words = upload(&random(2, b * d_in, -1.0, 1.0), &[b, d_in]);
    let wv = Tensor::parameter(&g, &random(3, d * d_in, -0.5, 0.5), &[d, d_in]).unwrap();
    let wt = Tensor::parameter(&g, &random(4, d * d_in, -0.5, 0.5), &[d, d_in]).unwrap();
    let nt = MatmulOptions { trans_a: false, trans_b: true };
    // Tiny two-layer "encoders" so the gradient flows through a nonlinearity.
    let embed_rows = |rows: std::ops::Range<usize>| -> Embeddings {
        let m = rows.len();
        let x = frames.narrow(0, rows.start * f, m * f).unwrap();
        let visual = x.matmul_t(&wv, nt).unwrap().tanh().unwrap().reshape(&[m, f, d]).unwrap();
        let t = words.narrow(0, rows.start, m).unwrap();
        let text = t.matmul_t(&wt, nt).unwrap().tanh().unwrap();
        Embeddings { visual, text }
    };
    let objective = Objective::new(Variant::T).with_logit_scale(10.0);

    let direct = embed_rows(0..b);
    let loss = objective.forward(&direct.visual, &direct.text).unwrap().loss;
    loss.backward().unwrap();
    let (want_v, want_t) = (wv.grad().unwrap().to_vec().unwrap(), wt.grad().unwrap().to_vec().unwrap());
    let want_loss = loss.item().unwrap();
    wv.zero_grad();
    wt.zero_grad();

    let rel = |got: &[f32], want: &[f32]| {
        let num: f32 = got.iter().zip(want).map(|(a, b)| (a - b).powi(2)).sum::<f32>().sqrt();
        let den: f32 = want.iter().map(|b| b * b).sum::<f32>().sqrt();
        num / den
    };
    // Eight micro-batches go through the cache (two passes each); one micro-batch is the
    // direct path (one pass).
    for (micro, passes) in [(8, 2 * b / 8), (b, 1)] {
        let calls = std::cell::Cell::new(0);
        let cached = gradcache::backward(
            b / micro,
            |i| {
                calls.set(calls.get() + 1);
                Ok(embed_rows(i * micro..(i + 1) * micro))
            },
            |v, t| Ok(objective.forward(v, t)?.loss),
        )
        .unwrap();
        assert_eq!(calls.get(), passes, "micro-batch {micro}: embed calls");
        assert!((cached.item().unwrap() - want_loss).abs() <= 1e-5 * want_loss.abs().max(1.0));
        let (got_v, got_t) = (wv.grad().unwrap().to_vec().unwrap(), wt.grad().unwrap().to_vec().unwrap());
        assert!(
            rel(&got_v, &want_v) <= 1e-4,
            "micro {micro}: visual grads differ by {}",
            rel(&got_v, &want_v)
        );
        assert!(rel(&got_t, &want_t) <= 1e-4, "micro {micro}: text grads differ by {}", rel(&got_t, &want_t));
        wv.zero_grad();
        wt.zero_grad();
    }
}

/// BatchNorm in train mode: gradient caching runs every micro-batch twice, yet the running
/// statistics and the batch counter see each micro-batch once, exactly as plain forwards would.
#[test]
fn batchnorm_running_statistics_are_updated_once_per_micro_batch() {
    use decisionnce::nn::{BatchNorm2d, Module, RandomWeights};
    let g = gpu();
    let (b, c, hw) = (6usize, 3usize, 4usize);
    let x = upload(&random(7, b * c * hw * hw, -2.0, 3.0), &[b, c, hw, hw]);
    let words = upload(&random(8, b * c * hw * hw, -1.0, 1.0), &[b, c * hw * hw]);
    let layer = |seed| {
        let mut bn = BatchNorm2d::load(&mut RandomWeights::new(&g, seed), "bn", c).unwrap();
        bn.training = true;
        bn
    };
    let embed = |bn: &BatchNorm2d, rows: std::ops::Range<usize>| -> Embeddings {
        let m = rows.len();
        let y =
            bn.forward(&x.narrow(0, rows.start, m).unwrap()).unwrap().reshape(&[m, 1, c * hw * hw]).unwrap();
        let visual = Tensor::cat(&[&y, &y.scale(0.5).unwrap()], 1).unwrap();
        Embeddings { visual, text: words.narrow(0, rows.start, m).unwrap() }
    };
    let objective = Objective::new(Variant::T).with_logit_scale(10.0);

    // Two micro-batches of 3 through the cache, and the whole batch as one (the direct path).
    for parts in [2, 1] {
        let m = b / parts;
        let (plain, cached) = (layer(9), layer(9));
        for i in 0..parts {
            embed(&plain, i * m..(i + 1) * m);
        }
        gradcache::backward(
            parts,
            |i| Ok(embed(&cached, i * m..(i + 1) * m)),
            |v, t| Ok(objective.forward(v, t)?.loss),
        )
        .unwrap();
        for ((name, want), (_, got)) in plain.buffers().iter().zip(cached.buffers()) {
            assert_close(name, &got.to_vec().unwrap(), &want.to_vec().unwrap(), 1e-6, 1e-6);
        }
        assert_eq!(plain.counters(), cached.counters());
        assert_eq!(cached.counters()[0].1, parts as i64);
    }
}

/// Encoders that share a trunk and an intermediate tensor: the cached gradient still equals the direct one (both
/// embeddings are back-propagated in one pass).
#[test]
fn a_shared_trunk_gets_the_full_batch_gradient() {
    let g = gpu();
    let (b, f, d_in, d) = (16usize, 2usize, 6usize, 5usize);
    let frames = upload(&random(11, b * f * d_in, -1.0, 1.0), &[b * f, d_in]);
    let words = upload(&random(12, b * d_in, -1.0, 1.0), &[b, d_in]);
    let trunk = Tensor::parameter(&g, &random(13, d * d_in, -0.5, 0.5), &[d, d_in]).unwrap();
    let nt = MatmulOptions { trans_a: false, trans_b: true };
    let embed_rows = |rows: std::ops::Range<usize>| -> Embeddings {
        let m = rows.len();
        let x = frames.narrow(0, rows.start * f, m * f).unwrap();
        // h feeds both embeddings: the text takes its first frame's features.
        let h = x.matmul_t(&trunk, nt).unwrap();
        let visual = h.tanh().unwrap().reshape(&[m, f, d]).unwrap();
        let own = words.narrow(0, rows.start, m).unwrap().matmul_t(&trunk, nt).unwrap();
        let text = h.reshape(&[m, f * d]).unwrap().narrow(1, 0, d).unwrap().add(&own).unwrap();
        Embeddings { visual, text }
    };
    let objective = Objective::new(Variant::P).with_logit_scale(5.0);
    let direct = embed_rows(0..b);
    objective.forward(&direct.visual, &direct.text).unwrap().loss.backward().unwrap();
    let want = trunk.grad().unwrap().to_vec().unwrap();
    trunk.zero_grad();
    gradcache::backward(4, |i| Ok(embed_rows(i * 4..(i + 1) * 4)), |v, t| Ok(objective.forward(v, t)?.loss))
        .unwrap();
    assert_close("trunk grad", &trunk.grad().unwrap().to_vec().unwrap(), &want, 1e-5, 1e-4);
}
