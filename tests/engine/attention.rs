use crate::common::*;
use decisionnce::ops::attention::{self, AttentionKernel, AttentionOptions, cpu};
use decisionnce::{Dtype, Tensor};

fn kernels() -> Vec<AttentionKernel> {
    let g = gpu();
    [AttentionKernel::Subgroup, AttentionKernel::Tiled, AttentionKernel::Short]
        .into_iter()
        .filter(|k| k.available(&g))
        .collect()
}

/// Whether `kernel` takes case `c` on this adapter (the short kernel refuses long heads on
/// software adapters; tested below).
fn kernel_takes(kernel: AttentionKernel, c: &Case) -> bool {
    kernel != AttentionKernel::Short || attention::short_fits(&gpu(), c.lq, c.lk, c.d)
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
        Case::new(2, 3, 2, 9, 128, false),
        Case::new(3, 2, 8, 8, 3, true),
    ];
    for kernel in kernels() {
        for c in cases.iter().filter(|c| kernel_takes(kernel, c)) {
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
        Case::new(2, 3, 2, 9, 128, false),
        Case::new(3, 2, 8, 8, 3, true),
    ];
    for kernel in kernels() {
        for c in cases.iter().filter(|c| kernel_takes(kernel, c)) {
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

/// The short kernel covers the tiny model's attention pool (one query over 5 keys), RN50's (1
/// query, 50 keys) and short heads on every adapter, is the default for unmasked ones where the
/// subgroup kernel is the adapter's, never for causal ones (a text's length is its batch's
/// longest instruction, which must not pick the kernel), and on a software adapter refuses heads
/// whose loops would outrun lavapipe's loop limiter, with an error naming the way out.
#[test]
fn short_kernel_takes_few_query_heads_and_refuses_long_ones_on_software() {
    let g = gpu();
    for (lq, lk) in [(1, 5), (7, 7), (1, 50), (8, 8)] {
        assert!(attention::short_fits(&g, lq, lk, 64), "{lq} x {lk}");
        // DECISIONNCE_ATTENTION, when set, chooses instead.
        if AttentionKernel::for_gpu(&g) == AttentionKernel::Subgroup && AttentionKernel::forced().is_none() {
            assert_eq!(
                attention::default_kernel(&g, lq, lk, 64, false),
                AttentionKernel::Short,
                "{lq} x {lk}"
            );
        }
        assert_ne!(attention::default_kernel(&g, lq, lk, 64, true), AttentionKernel::Short, "causal {lq}");
    }
    assert_ne!(attention::default_kernel(&g, 9, 9, 64, false), AttentionKernel::Short, "past SHORT_ROWS");
    if g.is_software() {
        let c = Case::new(1, 1, 200, 200, 64, true);
        assert!(!kernel_takes(AttentionKernel::Short, &c));
        let (q, k, v) = c.data(3);
        let (qt, kt, vt) = (upload(&q, &c.q_shape()), upload(&k, &c.k_shape()), upload(&v, &c.k_shape()));
        let err =
            attention::attention_with(&qt, &kt, &vt, true, AttentionKernel::Short).unwrap_err().to_string();
        assert!(err.contains("short kernel") && err.contains("subgroup or tiled"), "{err}");
        assert_ne!(
            attention::default_kernel(&g, 8, 2000, 64, false),
            AttentionKernel::Short,
            "8 x 2000 outruns the limit"
        );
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

/// `x` [batch, heads, len, d] (a case's layout) as [batch, len, heads, d].
fn token_major(x: &[f32], batch: usize, heads: usize, len: usize, d: usize) -> Vec<f32> {
    let mut out = vec![0.0; x.len()];
    for (b, h, l) in (0..batch).flat_map(|b| (0..heads).flat_map(move |h| (0..len).map(move |l| (b, h, l)))) {
        let (from, to) = (((b * heads + h) * len + l) * d, ((b * len + l) * heads + h) * d);
        out[to..to + d].copy_from_slice(&x[from..from + d]);
    }
    out
}

/// Q, K and V [batch, heads, len, d] packed as one projection's [batch, len, 3, heads, d].
fn pack(parts: [&[f32]; 3], batch: usize, heads: usize, len: usize, d: usize) -> Vec<f32> {
    let parts = parts.map(|x| token_major(x, batch, heads, len, d));
    let row = heads * d;
    (0..batch * len).flat_map(|t| parts.iter().flat_map(move |x| x[t * row..][..row].to_vec())).collect()
}

impl Case {
    fn token_q_shape(&self) -> Vec<usize> {
        vec![self.batch, self.lq, self.heads, self.d]
    }
    fn token_k_shape(&self) -> Vec<usize> {
        vec![self.batch, self.lk, self.heads, self.d]
    }
    /// `x` of Q's shape ([batch, heads, Lq, d]) as [batch, Lq, heads, d].
    fn token_q(&self, x: &[f32]) -> Vec<f32> {
        token_major(x, self.batch, self.heads, self.lq, self.d)
    }
    fn token_k(&self, x: &[f32]) -> Vec<f32> {
        token_major(x, self.batch, self.heads, self.lk, self.d)
    }
}

/// A case's Q, K, V and output gradient from `seed`, with the heads-major attention's output
/// and gradients on `kernel`: what the other layouts must give, rearranged.
struct HeadsMajor {
    q: Vec<f32>,
    k: Vec<f32>,
    v: Vec<f32>,
    g: Vec<f32>,
    o: Vec<f32>,
    dq: Vec<f32>,
    dk: Vec<f32>,
    dv: Vec<f32>,
}

fn heads_major(c: &Case, kernel: AttentionKernel, seed: u64) -> HeadsMajor {
    let (q, k, v) = c.data(seed);
    let g = random(seed + 5, c.batch * c.heads * c.lq * c.d, -1.0, 1.0);
    let (o, dq, dk, dv) =
        grads(c, &q, &k, &v, &g, &|q, k, v| attention::attention_with(q, k, v, c.causal, kernel).unwrap());
    HeadsMajor { q, k, v, g, o, dq, dk, dv }
}

/// Token-major Q, K and V ([batch, len, heads, d], read through their strides) give the
/// attention of the same values heads-major, forward and backward, on each kernel family:
/// several heads, queries and keys of different lengths (the attention pool's one query), causal.
#[test]
fn token_major_equals_heads_major_forward_and_backward() {
    let cases = [
        Case::new(2, 3, 5, 5, 64, true),
        Case::new(2, 4, 1, 5, 64, false),
        Case::new(3, 2, 7, 9, 16, false),
        Case::new(1, 4, 3, 3, 8, true),
        Case::new(2, 3, 17, 17, 5, true),
    ];
    for kernel in kernels() {
        for c in cases.iter().filter(|c| kernel_takes(kernel, c)) {
            let HeadsMajor { q, k, v, g, o: want_o, dq, dk, dv } = heads_major(c, kernel, 60 + c.d as u64);
            let leaf = |x: Vec<f32>, shape: &[usize]| Tensor::parameter(&gpu(), &x, shape).unwrap();
            let (qt, kt, vt) = (
                leaf(c.token_q(&q), &c.token_q_shape()),
                leaf(c.token_k(&k), &c.token_k_shape()),
                leaf(c.token_k(&v), &c.token_k_shape()),
            );
            let opts = AttentionOptions { causal: c.causal, kernel: Some(kernel), max_groups: None };
            let o = attention::attention_token_major(&qt, &kt, &vt, opts).unwrap();
            assert_eq!(o.shape(), c.token_q_shape().as_slice());
            o.backward_with(&upload(&c.token_q(&g), &c.token_q_shape())).unwrap();
            let what = format!("{kernel:?} {} token-major", c.label());
            let grad = |t: &Tensor| t.grad().unwrap().to_vec().unwrap();
            assert_close(&format!("{what} O"), &o.to_vec().unwrap(), &c.token_q(&want_o), 1e-6, 1e-5);
            assert_close(&format!("{what} dQ"), &grad(&qt), &c.token_q(&dq), 1e-6, 1e-5);
            assert_close(&format!("{what} dK"), &grad(&kt), &c.token_k(&dk), 1e-6, 1e-5);
            assert_close(&format!("{what} dV"), &grad(&vt), &c.token_k(&dv), 1e-6, 1e-5);
        }
    }
}

#[test]
fn token_major_gradients_match_finite_differences() {
    for kernel in kernels() {
        // Two heads, 2 queries over 3 keys: every stride differs from the contiguous layout's.
        let c = Case::new(1, 2, 2, 3, 3, false);
        let (q, k, v) = c.data(71);
        check_gradients(
            &format!("{kernel:?} token-major"),
            &[
                (c.token_q(&q), c.token_q_shape()),
                (c.token_k(&k), c.token_k_shape()),
                (c.token_k(&v), c.token_k_shape()),
            ],
            &|t| {
                let opts = AttentionOptions { causal: false, kernel: Some(kernel), max_groups: None };
                attention::attention_token_major(&t[0], &t[1], &t[2], opts)
            },
            1e-2,
            2e-2,
        );
    }
}

/// Q, K and V packed as one projection's [batch, len, 3, heads, d], read in place, give the
/// attention of the three tensors apart (token-major O) and their three gradients packed the
/// same way, on each kernel family, causal or not, with one and several heads, at head
/// dimensions whose thirds no binding offset could align (d = 3).
#[test]
fn packed_qkv_equals_three_tensors_forward_and_backward() {
    let cases = [
        Case::new(2, 3, 5, 5, 64, true),
        Case::new(1, 1, 16, 16, 64, false),
        Case::new(3, 2, 7, 7, 16, true),
        Case::new(1, 4, 3, 3, 8, false),
        Case::new(2, 1, 5, 5, 3, true),
    ];
    for kernel in kernels() {
        for c in cases.iter().filter(|c| kernel_takes(kernel, c)) {
            let HeadsMajor { q, k, v, g, o: want_o, dq, dk, dv } = heads_major(c, kernel, 90 + c.d as u64);
            let packed = pack([&q, &k, &v], c.batch, c.heads, c.lq, c.d);
            let shape = [c.batch, c.lq, 3, c.heads, c.d];
            let qkv = Tensor::parameter(&gpu(), &packed, &shape).unwrap();
            let opts = AttentionOptions { causal: c.causal, kernel: Some(kernel), max_groups: None };
            let o = attention::attention_packed_with(&qkv, opts).unwrap();
            assert_eq!(o.shape(), c.token_q_shape().as_slice());
            o.backward_with(&upload(&c.token_q(&g), &c.token_q_shape())).unwrap();
            let what = format!("{kernel:?} {} packed", c.label());
            assert_close(&format!("{what} O"), &o.to_vec().unwrap(), &c.token_q(&want_o), 1e-6, 1e-5);
            let want_grad = pack([&dq, &dk, &dv], c.batch, c.heads, c.lq, c.d);
            assert_close(
                &format!("{what} dQKV"),
                &qkv.grad().unwrap().to_vec().unwrap(),
                &want_grad,
                1e-6,
                1e-5,
            );
        }
    }
}

#[test]
fn packed_qkv_gradients_match_finite_differences() {
    let (b, l, h, d) = (1, 4, 2, 3);
    check_gradients(
        "packed attention, causal",
        &[(random(97, 3 * b * h * l * d, -2.0, 2.0), vec![b, l, 3, h, d])],
        &|t| attention::attention_packed(&t[0], true),
        1e-2,
        2e-2,
    );
}

#[test]
fn packed_qkv_rejects_bad_shapes() {
    let t = |shape: &[usize]| upload(&vec![0.0; shape.iter().product()], shape);
    let err = attention::attention_packed(&t(&[1, 4, 2, 1, 16]), false).unwrap_err().to_string();
    assert!(err.contains("[batch, len, 3, heads, head_dim]"), "{err}");
    assert!(attention::attention_packed(&t(&[1, 4, 3, 16]), false).is_err(), "rank 4");
    let err = attention::attention_packed(&t(&[1, 2, 3, 1, 129]), false).unwrap_err().to_string();
    assert!(err.contains("128"), "{err}");
}

/// Token-major shapes are checked, and named, as token-major.
#[test]
fn token_major_rejects_bad_shapes() {
    let t = |shape: &[usize]| upload(&vec![0.0; shape.iter().product()], shape);
    let opts = AttentionOptions::default();
    let q = t(&[1, 5, 2, 8]);
    let err = attention::attention_token_major(&t(&[5, 2, 8]), &q, &q, opts).unwrap_err().to_string();
    assert!(err.contains("[batch, len, heads, head_dim]"), "{err}");
    // Two heads in Q, three in K: the second dimension is the length here, the third the heads.
    let err = attention::attention_token_major(&q, &t(&[1, 5, 3, 8]), &t(&[1, 5, 3, 8]), opts).unwrap_err();
    assert!(err.to_string().contains("[1, 5, 2, 8]") && err.to_string().contains("[1, 5, 3, 8]"), "{err}");
    // Keys of another length are fine unmasked, refused causal.
    let k = t(&[1, 6, 2, 8]);
    assert!(attention::attention_token_major(&q, &k, &k, opts).is_ok());
    let causal = AttentionOptions { causal: true, ..opts };
    assert!(attention::attention_token_major(&q, &k, &k, causal).unwrap_err().to_string().contains("causal"));
}

/// A text block's attention with its three projections as one GEMM over a packed Q, K, V equals
/// the sliced reference (three projections of the stacked weight's row blocks): output and the
/// gradients of the input and every parameter, causal and not, one head and several.
#[test]
fn multihead_attention_packed_equals_the_sliced_reference() {
    use decisionnce::nn::{Module, MultiheadAttention, RandomWeights};
    let g = gpu();
    for (n, l, width, heads, causal) in [(2, 5, 64, 1, true), (3, 4, 32, 2, false), (1, 7, 48, 3, true)] {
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

/// |got - want| <= bound element by element; returns the worst ratio.
fn assert_within(what: &str, got: &[f32], want: &[f32], bound: &[f32]) -> f32 {
    assert_eq!(got.len(), want.len(), "{what}: length");
    let mut worst = 0.0f32;
    for i in 0..got.len() {
        let err = (got[i] - want[i]).abs();
        assert!(
            err <= bound[i],
            "{what}: element {i} is {} but should be {} (bound {:e})",
            got[i],
            want[i],
            bound[i]
        );
        worst = worst.max(err / bound[i]);
    }
    worst
}

/// The f64 attention and its gradients on f16-rounded inputs, each with an error bound for
/// f16 storage and f32 arithmetic: one f16 rounding of the result (2^-11 relative), k 2^-22 of
/// the magnitude of the terms with k = d + lq + lk + 16 (score dot products, softmax sums and
/// exp2's own error, which grows with the score range A = max scale |q| . |k|), and for the
/// gradients the f16 rounding of the saved O that delta = rowsum(dO * O) reads.
/// Returns [O, O bound, lse, lse bound, dQ, bound, dK, bound, dV, bound].
fn f16_reference(c: &Case, q: &[f32], k: &[f32], v: &[f32], g: &[f32]) -> [Vec<f32>; 10] {
    let (bh, lq, lk, d) = (c.batch * c.heads, c.lq, c.lk, c.d);
    let scale = 1.0 / (d as f64).sqrt();
    let eps = (d + lq + lk + 16) as f64 * 2f64.powi(-22);
    let r16 = 2f64.powi(-11);
    let tiny = 2f64.powi(-24);
    let at = |x: &[f32], h: usize, len: usize, i: usize, c: usize| x[(h * len + i) * d + c] as f64;
    let mut o = vec![0.0; bh * lq * d];
    let mut ob = vec![0.0; bh * lq * d];
    let mut lse = vec![0.0; bh * lq];
    let mut lseb = vec![0.0; bh * lq];
    let (mut dq, mut dqb) = (vec![0.0; bh * lq * d], vec![0.0; bh * lq * d]);
    let (mut dk, mut dkb) = (vec![0.0; bh * lk * d], vec![0.0; bh * lk * d]);
    let (mut dv, mut dvb) = (vec![0.0; bh * lk * d], vec![0.0; bh * lk * d]);
    for h in 0..bh {
        for i in 0..lq {
            let end = if c.causal { (i + 1).min(lk) } else { lk };
            let s: Vec<f64> = (0..end)
                .map(|j| scale * (0..d).map(|e| at(q, h, lq, i, e) * at(k, h, lk, j, e)).sum::<f64>())
                .collect();
            let sabs = (0..end)
                .map(|j| scale * (0..d).map(|e| (at(q, h, lq, i, e) * at(k, h, lk, j, e)).abs()).sum::<f64>())
                .fold(0.0, f64::max);
            let a = 1.0 + sabs;
            let m = s.iter().copied().fold(f64::MIN, f64::max);
            let z: f64 = s.iter().map(|x| (x - m).exp()).sum();
            let p: Vec<f64> = s.iter().map(|x| (x - m).exp() / z).collect();
            let row = h * lq + i;
            lse[row] = m + z.ln();
            lseb[row] = eps * (a + lse[row].abs()) + tiny;
            let mut orow = vec![0.0; d];
            for e in 0..d {
                let val: f64 = (0..end).map(|j| p[j] * at(v, h, lk, j, e)).sum();
                let mag: f64 = (0..end).map(|j| p[j] * at(v, h, lk, j, e).abs()).sum();
                orow[e] = val;
                o[row * d + e] = val;
                ob[row * d + e] = r16 * val.abs() + eps * a * mag + tiny;
            }
            let go: Vec<f64> = (0..d).map(|e| at(g, h, lq, i, e)).collect();
            let delta: f64 = (0..d).map(|e| go[e] * orow[e]).sum();
            let delta_abs: f64 = (0..d).map(|e| (go[e] * orow[e]).abs()).sum();
            for j in 0..end {
                let dp: f64 = (0..d).map(|e| go[e] * at(v, h, lk, j, e)).sum();
                let dp_abs: f64 = (0..d).map(|e| (go[e] * at(v, h, lk, j, e)).abs()).sum();
                let ds = p[j] * (dp - delta) * scale;
                let ds_err = p[j] * scale * (a * eps * (dp_abs + delta_abs) + r16 * delta_abs);
                for e in 0..d {
                    let (qe, ke) = (at(q, h, lq, i, e), at(k, h, lk, j, e));
                    dq[row * d + e] += ds * ke;
                    dqb[row * d + e] += ds_err * ke.abs();
                    dk[(h * lk + j) * d + e] += ds * qe;
                    dkb[(h * lk + j) * d + e] += ds_err * qe.abs();
                    dv[(h * lk + j) * d + e] += p[j] * go[e];
                    dvb[(h * lk + j) * d + e] += eps * a * p[j] * go[e].abs();
                }
            }
        }
    }
    let f = |x: Vec<f64>| x.into_iter().map(|v| v as f32).collect::<Vec<f32>>();
    let fin = |val: &[f64], err: Vec<f64>| -> Vec<f32> {
        err.iter().zip(val).map(|(e, v)| (e + r16 * v.abs() + tiny) as f32).collect()
    };
    let (dqb, dkb, dvb) = (fin(&dq, dqb), fin(&dk, dkb), fin(&dv, dvb));
    [f(o), f(ob), f(lse), f(lseb), f(dq), dqb, f(dk), dkb, f(dv), dvb]
}

/// f16 Q, K, V, O and gradients (f32 softmax, lse and accumulators) on both kernel families,
/// causal and not, batch 1 and 3, L = 77 and 5, odd and vec4 head dimensions, and the pool's
/// one query against many keys, against the f64 reference on the same f16 inputs.
#[test]
fn f16_fused_forward_and_backward_match_reference() {
    if !f16_or_skip("f16_fused_forward_and_backward_match_reference") {
        return;
    }
    let gpu = gpu();
    let cases = [
        Case::new(1, 2, 77, 77, 64, true),
        Case::new(3, 1, 5, 5, 8, false),
        Case::new(3, 2, 5, 5, 3, true),
        Case::new(1, 1, 77, 77, 5, false),
        Case::new(2, 1, 1, 50, 64, false),
    ];
    // The subgroup kernel also with two row groups per lane (its phased causal loop).
    let mut runs: Vec<(AttentionKernel, &Case, Option<u32>)> = kernels()
        .into_iter()
        .flat_map(|k| cases.iter().filter(move |c| kernel_takes(k, c)).map(move |c| (k, c, None)))
        .collect();
    let grouped = Case::new(1, 1, 77, 77, 8, true);
    if AttentionKernel::Subgroup.available(&gpu) {
        runs.push((AttentionKernel::Subgroup, &grouped, Some(2)));
    }
    let mut worst = 0.0f32;
    for (kernel, c, max_groups) in runs {
        {
            let (q, k, v) = c.data((c.lq * 29 + c.d) as u64);
            let (q, k, v) = (round16(q), round16(k), round16(v));
            let g = round16(random(7, c.batch * c.heads * c.lq * c.d, -1.0, 1.0));
            let leaf = |x: &[f32], s: &[usize]| {
                Tensor::from_slice_dtype(&gpu, x, s, Dtype::F16).unwrap().requires_grad_()
            };
            let (qt, kt, vt) = (leaf(&q, &c.q_shape()), leaf(&k, &c.k_shape()), leaf(&v, &c.k_shape()));
            let opts = AttentionOptions { causal: c.causal, kernel: Some(kernel), max_groups };
            let [ro, rob, rl, rlb, rdq, rdqb, rdk, rdkb, rdv, rdvb] = f16_reference(c, &q, &k, &v, &g);
            let what = format!("f16 {kernel:?} groups {max_groups:?} {}", c.label());
            let (o, lse) = attention::forward_with_lse(&qt, &kt, &vt, opts).unwrap();
            assert_eq!((o.dtype(), lse.dtype()), (Dtype::F16, Dtype::F32), "{what}");
            worst = worst.max(assert_within(&format!("{what} O"), &o.to_vec().unwrap(), &ro, &rob));
            worst = worst.max(assert_within(&format!("{what} lse"), &lse.to_vec().unwrap(), &rl, &rlb));
            let o = attention::attention_with_options(&qt, &kt, &vt, opts).unwrap();
            o.backward_with(&Tensor::from_slice_dtype(&gpu, &g, &c.q_shape(), Dtype::F16).unwrap()).unwrap();
            for (name, t, want, bound) in
                [("dQ", &qt, &rdq, &rdqb), ("dK", &kt, &rdk, &rdkb), ("dV", &vt, &rdv, &rdvb)]
            {
                let grad = t.grad().unwrap();
                assert_eq!(grad.dtype(), Dtype::F16, "{what} {name}");
                worst =
                    worst.max(assert_within(&format!("{what} {name}"), &grad.to_vec().unwrap(), want, bound));
            }
        }
    }
    eprintln!("f16 attention: worst error {worst:.3} of its bound");
    // One dtype for Q, K and V.
    let q16 = Tensor::from_slice_dtype(&gpu, &[0.0; 8], &[1, 1, 2, 4], Dtype::F16).unwrap();
    let err =
        attention::attention(&q16, &upload(&[0.0; 8], &[1, 1, 2, 4]), &q16, false).unwrap_err().to_string();
    assert!(err.contains("one dtype"), "{err}");
}

/// A packed f16 Q, K, V equals the three tensors apart, forward and backward, bit for bit: the
/// same kernels read the same values through other strides (d = 3 included, whose f16 thirds
/// are 6 bytes a row).
#[test]
fn f16_packed_qkv_equals_three_tensors() {
    if !f16_or_skip("f16_packed_qkv_equals_three_tensors") {
        return;
    }
    let gpu = gpu();
    let cases =
        [Case::new(1, 1, 16, 16, 64, false), Case::new(1, 1, 5, 5, 3, true), Case::new(3, 2, 7, 7, 16, true)];
    for kernel in kernels() {
        for c in cases.iter().filter(|c| kernel_takes(kernel, c)) {
            let per_part = c.batch * c.heads * c.lq * c.d;
            let (q, k, v) = c.data(40 + c.d as u64);
            let (q, k, v) = (round16(q), round16(k), round16(v));
            let g = round16(random(41, per_part, -1.0, 1.0));
            let seed = Tensor::from_slice_dtype(&gpu, &g, &c.q_shape(), Dtype::F16).unwrap();
            let leaf = |x: &[f32], s: &[usize]| {
                Tensor::from_slice_dtype(&gpu, x, s, Dtype::F16).unwrap().requires_grad_()
            };
            let (qt, kt, vt) = (leaf(&q, &c.q_shape()), leaf(&k, &c.k_shape()), leaf(&v, &c.k_shape()));
            let opts = AttentionOptions { causal: c.causal, kernel: Some(kernel), max_groups: None };
            let want = attention::attention_with_options(&qt, &kt, &vt, opts).unwrap();
            want.backward_with(&seed).unwrap();
            let read = |t: &Tensor| t.grad().unwrap().to_vec().unwrap();
            let want_grad = pack([&read(&qt), &read(&kt), &read(&vt)], c.batch, c.heads, c.lq, c.d);
            let qkv =
                leaf(&pack([&q, &k, &v], c.batch, c.heads, c.lq, c.d), &[c.batch, c.lq, 3, c.heads, c.d]);
            let o = attention::attention_packed_with(&qkv, opts).unwrap();
            let token_seed =
                Tensor::from_slice_dtype(&gpu, &c.token_q(&g), &c.token_q_shape(), Dtype::F16).unwrap();
            o.backward_with(&token_seed).unwrap();
            let what = format!("f16 {kernel:?} {} packed", c.label());
            assert_eq!(o.dtype(), Dtype::F16, "{what}");
            assert_eq!(o.to_vec().unwrap(), c.token_q(&want.to_vec().unwrap()), "{what} O");
            let grad = qkv.grad().unwrap();
            assert_eq!(grad.dtype(), Dtype::F16, "{what}");
            assert_eq!(grad.to_vec().unwrap(), want_grad, "{what} dQKV");
        }
    }
}
