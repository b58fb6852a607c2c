use crate::common::*;
use decisionnce::{Gpu, Tensor, no_grad};

#[test]
fn gradient_accumulates_when_a_tensor_is_used_twice() {
    // y = sum(x * x + x) -> dy/dx = 2x + 1
    let x = Tensor::parameter(&gpu(), &[1.0, -2.0, 3.0], &[3]).unwrap();
    x.mul(&x).unwrap().add(&x).unwrap().sum_all().unwrap().backward().unwrap();
    assert_eq!(x.grad().unwrap().to_vec().unwrap(), vec![3.0, -3.0, 7.0]);
    // A second backward adds to the stored gradient until it is zeroed.
    x.square().unwrap().sum_all().unwrap().backward().unwrap();
    assert_eq!(x.grad().unwrap().to_vec().unwrap(), vec![5.0, -7.0, 13.0]);
    x.zero_grad();
    assert!(x.grad().is_none());
}

#[test]
fn no_grad_records_nothing_and_backward_needs_a_graph() {
    let w = Tensor::parameter(&gpu(), &[1.0, 2.0], &[2]).unwrap();
    let y = {
        let _g = no_grad();
        w.square().unwrap().sum_all().unwrap()
    };
    assert!(!y.requires_grad());
    assert!(y.backward().is_err());
    assert!(decisionnce::is_grad_enabled());
    let z = w.square().unwrap().sum_all().unwrap();
    assert!(z.requires_grad() && !z.is_leaf() && w.is_leaf());
    z.backward().unwrap();
    let err = z.backward().unwrap_err().to_string();
    assert!(err.contains("second time"), "{err}");
    let v = w.square().unwrap();
    assert!(v.backward().unwrap_err().to_string().contains("scalar"));
    assert!(!v.detach().requires_grad());
}

#[test]
fn only_inputs_that_need_it_get_gradients() {
    let a = Tensor::parameter(&gpu(), &[1.0, 2.0], &[2]).unwrap();
    let b = upload(&[3.0, 4.0], &[2]);
    a.mul(&b).unwrap().sum_all().unwrap().backward().unwrap();
    assert_eq!(a.grad().unwrap().to_vec().unwrap(), vec![3.0, 4.0]);
    assert!(b.grad().is_none());
}

#[test]
fn saved_activations_are_released_during_backward() {
    // Own device so other tests do not disturb the pool counters.
    let g = Gpu::from_env().unwrap();
    let n = 1 << 16; // 256 KiB per activation
    let w = Tensor::parameter(&g, &vec![0.5; n], &[n]).unwrap();
    let depth = 12;
    let build = || {
        let mut h = w.clone();
        for _ in 0..depth {
            h = h.tanh().unwrap();
        }
        h.sum_all().unwrap()
    };
    let loss = build();
    g.sync().unwrap();
    let after_forward = g.pool_stats().live_bytes;
    g.reset_peak_memory();
    loss.backward().unwrap();
    g.sync().unwrap();
    let stats = g.pool_stats();
    let act = 4 * n as u64;
    // Forward holds `depth` saved activations; backward frees each as it goes, so the peak stays
    // near the forward footprint plus a couple of gradient buffers, never twice the graph.
    assert!(after_forward >= depth as u64 * act, "forward keeps its activations: {after_forward}");
    assert!(
        stats.peak_live_bytes <= after_forward + 3 * act,
        "peak {} vs forward {after_forward}",
        stats.peak_live_bytes
    );
    drop(loss);
    let w_grad = w.grad().unwrap();
    assert_eq!(w_grad.shape(), &[n]);
    drop(w_grad);
    // Everything but the parameter, its gradient and the small scratch is back in the pool.
    assert!(g.pool_stats().live_bytes <= 3 * act, "live after backward: {}", g.pool_stats().live_bytes);
    // The pool reuses buffers: a second identical step creates none.
    let created = g.pool_stats().created;
    w.zero_grad();
    build().backward().unwrap();
    g.sync().unwrap();
    assert_eq!(g.pool_stats().created, created, "second step should reuse pooled buffers");
}

/// A two-layer MLP trained by plain gradient descent on the engine's own autograd.
#[test]
fn mlp_regression_loss_falls_tenfold() {
    let g = gpu();
    let (n, d_in, hidden) = (64usize, 4usize, 32usize);
    let x = random(11, n * d_in, -1.0, 1.0);
    // Target: a smooth nonlinear function of the inputs.
    let y: Vec<f32> = x.chunks(d_in).map(|r| (r[0] * 1.5).sin() + r[1] * r[2] - 0.5 * r[3]).collect();
    let xt = upload(&x, &[n, d_in]);
    let yt = upload(&y, &[n, 1]);
    let scale1 = (1.0 / d_in as f32).sqrt();
    let scale2 = (1.0 / hidden as f32).sqrt();
    let w1 = Tensor::parameter(&g, &random(12, d_in * hidden, -scale1, scale1), &[d_in, hidden]).unwrap();
    let b1 = Tensor::parameter(&g, &vec![0.0; hidden], &[hidden]).unwrap();
    let w2 = Tensor::parameter(&g, &random(13, hidden, -scale2, scale2), &[hidden, 1]).unwrap();
    let b2 = Tensor::parameter(&g, &[0.0], &[1]).unwrap();
    let params = [&w1, &b1, &w2, &b2];
    let lr = 0.1;
    let mut losses = Vec::new();
    for _ in 0..300 {
        let h = xt.matmul(&w1).unwrap().add(&b1).unwrap().tanh().unwrap();
        let pred = h.matmul(&w2).unwrap().add(&b2).unwrap();
        let loss = pred.sub(&yt).unwrap().square().unwrap().mean_all().unwrap();
        loss.backward().unwrap();
        losses.push(loss);
        // SGD step on the device.
        let _ng = no_grad();
        for p in params {
            let grad = p.grad().unwrap();
            let updated = p.sub(&grad.scale(lr).unwrap()).unwrap();
            p.assign_(&updated).unwrap();
            p.zero_grad();
        }
    }
    let first = losses[0].item().unwrap();
    let last = losses.last().unwrap().item().unwrap();
    assert!(last * 10.0 <= first, "loss went from {first} to {last}");
}

#[test]
fn thousands_of_dispatches_fit_in_one_submit() {
    // Own device: the submit counter must not see other tests' readbacks.
    let g = Gpu::from_env().unwrap();
    let t = Tensor::zeros(&g, &[16]).unwrap();
    g.sync().unwrap();
    let before = g.dispatch_stats();
    for i in 0..5000 {
        t.fill_(i as f32).unwrap();
    }
    assert_eq!(t.to_vec().unwrap(), vec![4999.0; 16]);
    let after = g.dispatch_stats();
    assert_eq!(after.dispatches - before.dispatches, 5000);
    assert_eq!(after.submits - before.submits, 1, "one submit for the whole batch");
}
