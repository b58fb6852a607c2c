use crate::common::*;
use decisionnce::Tensor;
use decisionnce::ops::attention::{self, AttentionKernel, AttentionOptions, cpu};

fn kernels() -> Vec<AttentionKernel> {
    let g = gpu();
    [AttentionKernel::Subgroup, AttentionKernel::Tiled].into_iter().filter(|k| k.available(&g)).collect()
}

struct Case {
    batch: usize,
    heads: usize,
    lq: usize,
    lk: usize,
    d: usize,
    causal: bool,
}

impl Case {
    fn new(batch: usize, heads: usize, lq: usize, lk: usize, d: usize, causal: bool) -> Self {
        Self { batch, heads, lq, lk, d, causal }
    }
    fn data(&self, seed: u64) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
        let bh = self.batch * self.heads;
        // Scores spread over several units so the softmax is far from uniform.
        (
            random(seed, bh * self.lq * self.d, -2.0, 2.0),
            random(seed + 1, bh * self.lk * self.d, -2.0, 2.0),
            random(seed + 2, bh * self.lk * self.d, -1.0, 1.0),
        )
    }
    fn q_shape(&self) -> Vec<usize> {
        vec![self.batch, self.heads, self.lq, self.d]
    }
    fn k_shape(&self) -> Vec<usize> {
        vec![self.batch, self.heads, self.lk, self.d]
    }
    fn label(&self) -> String {
        format!(
            "b{} h{} lq{} lk{} d{}{}",
            self.batch,
            self.heads,
            self.lq,
            self.lk,
            self.d,
            if self.causal { " causal" } else { "" }
        )
    }
}

fn check_forward(c: &Case, kernel: AttentionKernel) {
    check_forward_groups(c, kernel, None);
}

fn check_forward_groups(c: &Case, kernel: AttentionKernel, max_groups: Option<u32>) {
    let (q, k, v) = c.data((c.lq * 131 + c.d * 7 + c.lk) as u64);
    let (qt, kt, vt) = (upload(&q, &c.q_shape()), upload(&k, &c.k_shape()), upload(&v, &c.k_shape()));
    let opts = AttentionOptions { causal: c.causal, kernel: Some(kernel), max_groups };
    let (o, lse) = attention::forward_with_lse(&qt, &kt, &vt, opts).unwrap();
    assert_eq!(o.shape(), c.q_shape().as_slice());
    let (want_o, want_lse) = cpu::attention(&q, &k, &v, c.batch * c.heads, c.lq, c.lk, c.d, c.causal);
    let what = format!("{kernel:?} groups {max_groups:?} {}", c.label());
    assert_close(&format!("{what} O"), &o.to_vec().unwrap(), &want_o, 2e-5, 2e-4);
    assert_close(&format!("{what} lse"), &lse.to_vec().unwrap(), &want_lse, 2e-5, 2e-5);
}

#[test]
fn fused_forward_matches_reference() {
    let cases = [
        Case::new(1, 1, 1, 1, 1, false),
        Case::new(1, 1, 1, 1, 1, true),
        Case::new(2, 3, 5, 5, 8, true),
        Case::new(1, 2, 77, 77, 64, true),
        Case::new(1, 1, 77, 77, 64, false),
        Case::new(2, 1, 1, 50, 64, false),
        Case::new(1, 2, 50, 50, 3, false),
        Case::new(1, 1, 33, 33, 128, true),
        Case::new(1, 1, 17, 40, 5, false),
    ];
    for kernel in kernels() {
        for c in &cases {
            check_forward(c, kernel);
        }
    }
}

#[test]
fn fused_forward_splits_a_grid_of_many_heads() {
    // More (batch, head) pairs than one grid dimension holds.
    let c = Case::new(70_000, 1, 1, 2, 1, false);
    for kernel in kernels() {
        check_forward(&c, kernel);
    }
}

fn grads(
    c: &Case,
    q: &[f32],
    k: &[f32],
    v: &[f32],
    g: &[f32],
    f: &dyn Fn(&Tensor, &Tensor, &Tensor) -> Tensor,
) -> (Vec<f32>, Vec<f32>, Vec<f32>, Vec<f32>) {
    let gpu = gpu();
    let qt = Tensor::parameter(&gpu, q, &c.q_shape()).unwrap();
    let kt = Tensor::parameter(&gpu, k, &c.k_shape()).unwrap();
    let vt = Tensor::parameter(&gpu, v, &c.k_shape()).unwrap();
    let o = f(&qt, &kt, &vt);
    o.backward_with(&upload(g, &c.q_shape())).unwrap();
    let read = |t: &Tensor| t.grad().unwrap().to_vec().unwrap();
    (o.to_vec().unwrap(), read(&qt), read(&kt), read(&vt))
}

#[test]
fn fused_backward_matches_reference() {
    let cases = [
        Case::new(1, 2, 77, 77, 64, true),
        Case::new(2, 1, 1, 50, 64, false),
        Case::new(1, 1, 5, 5, 8, false),
        Case::new(2, 3, 17, 17, 5, true),
        Case::new(1, 1, 40, 9, 1, false),
    ];
    for kernel in kernels() {
        for c in &cases {
            let (q, k, v) = c.data((c.lq * 17 + c.d) as u64);
            let g = random(5, c.batch * c.heads * c.lq * c.d, -1.0, 1.0);
            let (_, dq, dk, dv) = grads(c, &q, &k, &v, &g, &|q, k, v| {
                attention::attention_with(q, k, v, c.causal, kernel).unwrap()
            });
            let bh = c.batch * c.heads;
            let (wq, wk, wv) = cpu::attention_backward(&q, &k, &v, &g, bh, c.lq, c.lk, c.d, c.causal);
            let what = format!("{kernel:?} {}", c.label());
            assert_close(&format!("{what} dQ"), &dq, &wq, 1e-4, 1e-3);
            assert_close(&format!("{what} dK"), &dk, &wk, 1e-4, 1e-3);
            assert_close(&format!("{what} dV"), &dv, &wv, 1e-4, 1e-3);
        }
    }
}

#[test]
fn fused_agrees_with_the_unfused_composition() {
    for c in [
        Case::new(2, 2, 77, 77, 64, true),
        Case::new(1, 3, 50, 50, 64, false),
        Case::new(3, 1, 1, 50, 64, false),
    ] {
        let (q, k, v) = c.data(41);
        let g = random(42, c.batch * c.heads * c.lq * c.d, -1.0, 1.0);
        let unfused =
            grads(&c, &q, &k, &v, &g, &|q, k, v| attention::attention_unfused(q, k, v, c.causal).unwrap());
        let fused = grads(&c, &q, &k, &v, &g, &|q, k, v| attention::attention(q, k, v, c.causal).unwrap());
        for (what, a, b) in [
            ("O", &fused.0, &unfused.0),
            ("dQ", &fused.1, &unfused.1),
            ("dK", &fused.2, &unfused.2),
            ("dV", &fused.3, &unfused.3),
        ] {
            assert_close(&format!("{} {what}", c.label()), a, b, 1e-4, 1e-3);
        }
    }
}

#[test]
fn fused_backward_matches_finite_differences() {
    for kernel in kernels() {
        for c in [Case::new(1, 1, 3, 3, 4, true), Case::new(1, 2, 2, 3, 3, false)] {
            let (q, k, v) = c.data(7);
            check_gradients(
                &format!("{kernel:?} {}", c.label()),
                &[(q, c.q_shape()), (k, c.k_shape()), (v, c.k_shape())],
                &|t| attention::attention_with(&t[0], &t[1], &t[2], c.causal, kernel),
                1e-2,
                2e-2,
            );
        }
    }
}

#[test]
fn attention_rejects_bad_shapes() {
    let t = |shape: &[usize]| upload(&vec![0.0; shape.iter().product()], shape);
    let q = t(&[1, 2, 5, 8]);
    let err = attention::attention(&t(&[2, 5, 8]), &q, &q, false).unwrap_err().to_string();
    assert!(err.contains("[batch, heads, len, head_dim]"), "{err}");
    let err = attention::attention(&q, &t(&[1, 2, 5, 8]), &t(&[1, 2, 4, 8]), false).unwrap_err().to_string();
    assert!(err.contains("V must have K's shape"), "{err}");
    assert!(attention::attention(&q, &t(&[1, 3, 5, 8]), &t(&[1, 3, 5, 8]), false).is_err());
    let err = attention::attention(&q, &t(&[1, 2, 6, 8]), &t(&[1, 2, 6, 8]), true).unwrap_err().to_string();
    assert!(err.contains("causal"), "{err}");
    let wide = t(&[1, 1, 2, 129]);
    assert!(attention::attention(&wide, &wide, &wide, false).unwrap_err().to_string().contains("128"));
    assert!(attention::attention_unfused(&q, &t(&[1, 2, 6, 8]), &t(&[1, 2, 6, 8]), true).is_err());
}

#[test]
fn subgroup_kernel_with_several_row_groups() {
    // More owned rows per lane: one block covers a head, and causal programs run in phases.
    if !AttentionKernel::Subgroup.available(&gpu()) {
        return;
    }
    for groups in [2, 3] {
        for c in [
            Case::new(1, 2, 77, 77, 8, true),
            Case::new(2, 1, 77, 77, 5, false),
            Case::new(1, 1, 50, 50, 8, true),
        ] {
            check_forward_groups(&c, AttentionKernel::Subgroup, Some(groups));
            let (q, k, v) = c.data(23);
            let g = random(24, c.batch * c.heads * c.lq * c.d, -1.0, 1.0);
            let opts = AttentionOptions {
                causal: c.causal,
                kernel: Some(AttentionKernel::Subgroup),
                max_groups: Some(groups),
            };
            let (_, dq, dk, dv) = grads(&c, &q, &k, &v, &g, &|q, k, v| {
                attention::attention_with_options(q, k, v, opts).unwrap()
            });
            let (wq, wk, wv) =
                cpu::attention_backward(&q, &k, &v, &g, c.batch * c.heads, c.lq, c.lk, c.d, c.causal);
            let what = format!("groups {groups} {}", c.label());
            assert_close(&format!("{what} dQ"), &dq, &wq, 1e-4, 1e-3);
            assert_close(&format!("{what} dK"), &dk, &wk, 1e-4, 1e-3);
            assert_close(&format!("{what} dV"), &dv, &wv, 1e-4, 1e-3);
        }
    }
    let q = upload(&[0.0; 8], &[1, 1, 2, 4]);
    let opts = AttentionOptions { max_groups: Some(9), ..Default::default() };
    assert!(attention::attention_with_options(&q, &q, &q, opts).is_err());
}

/// Q, K and V packed into one [3, batch, heads, len, d] tensor, each third bound at its offset,
/// give the attention of the three tensors apart and their three gradients stacked, on each
/// kernel family, causal or not, with one and several heads.
#[test]
fn packed_qkv_equals_three_tensors_forward_and_backward() {
    let cases = [
        Case::new(2, 3, 5, 5, 64, true),
        Case::new(1, 1, 16, 16, 64, false),
        Case::new(3, 2, 7, 7, 16, true),
        Case::new(1, 4, 3, 3, 8, false),
    ];
    let mut ran = 0;
    for kernel in kernels() {
        for c in &cases {
            let per_part = c.batch * c.heads * c.lq * c.d;
            if !attention::packed_fits(&gpu(), per_part) {
                continue;
            }
            ran += 1;
            let (q, k, v) = c.data(90 + c.d as u64);
            let g = random(95, per_part, -1.0, 1.0);
            let (want_o, dq, dk, dv) = grads(c, &q, &k, &v, &g, &|q, k, v| {
                attention::attention_with(q, k, v, c.causal, kernel).unwrap()
            });
            let packed: Vec<f32> = [q, k, v].concat();
            let shape = [3, c.batch, c.heads, c.lq, c.d];
            let qkv = Tensor::parameter(&gpu(), &packed, &shape).unwrap();
            let opts = AttentionOptions { causal: c.causal, kernel: Some(kernel), max_groups: None };
            let o = attention::attention_packed_with(&qkv, opts).unwrap();
            assert_eq!(o.shape(), c.q_shape().as_slice());
            o.backward_with(&upload(&g, &c.q_shape())).unwrap();
            let what = format!("{kernel:?} {} packed", c.label());
            assert_close(&format!("{what} O"), &o.to_vec().unwrap(), &want_o, 1e-6, 1e-5);
            let want_grad = [dq, dk, dv].concat();
            assert_close(
                &format!("{what} dQKV"),
                &qkv.grad().unwrap().to_vec().unwrap(),
                &want_grad,
                1e-6,
                1e-5,
            );
        }
    }
    assert!(ran >= 2, "packed shapes of 64-element multiples fit every adapter");
}

#[test]
fn packed_qkv_gradients_match_finite_differences() {
    // 1 x 1 x 4 x 4 = 16 elements a part: 64 bytes, a multiple of 16-byte offset alignments.
    let (b, h, l, d) = (1, 1, 4, 4);
    if !attention::packed_fits(&gpu(), b * h * l * d) {
        return;
    }
    check_gradients(
        "packed attention, causal",
        &[(random(97, 3 * b * h * l * d, -2.0, 2.0), vec![3, b, h, l, d])],
        &|t| attention::attention_packed(&t[0], true),
        1e-2,
        2e-2,
    );
}

#[test]
fn packed_qkv_rejects_bad_shapes() {
    let t = |shape: &[usize]| upload(&vec![0.0; shape.iter().product()], shape);
    let err = attention::attention_packed(&t(&[2, 1, 1, 4, 16]), false).unwrap_err().to_string();
    assert!(err.contains("[3, batch, heads, len, head_dim]"), "{err}");
    assert!(attention::attention_packed(&t(&[3, 1, 4, 16]), false).is_err(), "rank 4");
    // 1 x 1 x 1 x 3 = 3 floats a part: 12 bytes, never a multiple of an offset alignment.
    let err = attention::attention_packed(&t(&[3, 1, 1, 1, 3]), false).unwrap_err().to_string();
    assert!(err.contains("alignment") || err.contains("multiples"), "{err}");
}

/// A text block's attention with its three projections as one GEMM over a packed Q, K, V equals
/// the sliced reference (three projections of the stacked weight's row blocks): output and the
/// gradients of the input and every parameter, causal and not, one head and several.
#[test]
fn multihead_attention_packed_equals_the_sliced_reference() {
    use decisionnce::nn::{Module, MultiheadAttention, RandomWeights};
    let g = gpu();
    for (n, l, width, heads, causal) in [(2, 5, 64, 1, true), (3, 4, 32, 2, false), (1, 7, 48, 3, true)] {
        if !attention::packed_fits(&g, n * l * width) {
            continue;
        }
        let what = format!("n{n} l{l} width {width} heads {heads} causal {causal}");
        let xd = random(300 + l as u64, n * l * width, -1.0, 1.0);
        let gd = random(310 + l as u64, n * l * width, -1.0, 1.0);
        let run = |packed: bool| -> Vec<Vec<f32>> {
            let mha =
                MultiheadAttention::load(&mut RandomWeights::new(&g, 7 + heads as u64), "attn", width, heads)
                    .unwrap();
            let x = Tensor::parameter(&g, &xd, &[n, l, width]).unwrap();
            let y =
                if packed { mha.forward_packed(&x, causal) } else { mha.forward_sliced(&x, causal) }.unwrap();
            y.backward_with(&upload(&gd, &[n, l, width])).unwrap();
            let mut out = vec![y.to_vec().unwrap(), x.grad().unwrap().to_vec().unwrap()];
            out.extend(mha.parameters().iter().map(|(_, p)| p.grad().unwrap().to_vec().unwrap()));
            out
        };
        let (got, want) = (run(true), run(false));
        assert_eq!(got.len(), want.len());
        for (i, (a, b)) in got.iter().zip(&want).enumerate() {
            assert_close(&format!("{what}: output {i}"), a, b, 1e-5, 1e-4);
        }
    }
}
