//! Gradient caching gives the direct full-batch gradient (no batch-coupled layers here).

use crate::common::*;
use decisionnce::decisionnce::{Objective, Variant};
use decisionnce::train::gradcache::{self, Embeddings};
use decisionnce::{Tensor, ops::MatmulOptions};

#[test]
fn micro_batches_of_8_give_the_full_batch_64_gradient() {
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

    let micro = 8;
    let cached = gradcache::backward(
        b / micro,
        |i| Ok(embed_rows(i * micro..(i + 1) * micro)),
        |v, t| Ok(objective.forward(v, t)?.loss),
    )
    .unwrap();
    assert!((cached.item().unwrap() - want_loss).abs() <= 1e-5 * want_loss.abs().max(1.0));
    let rel = |got: &[f32], want: &[f32]| {
        let num: f32 = got.iter().zip(want).map(|(a, b)| (a - b).powi(2)).sum::<f32>().sqrt();
        let den: f32 = want.iter().map(|b| b * b).sum::<f32>().sqrt();
        num / den
    };
    let (got_v, got_t) = (wv.grad().unwrap().to_vec().unwrap(), wt.grad().unwrap().to_vec().unwrap());
    assert!(rel(&got_v, &want_v) <= 1e-4, "visual grads differ by {}", rel(&got_v, &want_v));
    assert!(rel(&got_t, &want_t) <= 1e-4, "text grads differ by {}", rel(&got_t, &want_t));
}
