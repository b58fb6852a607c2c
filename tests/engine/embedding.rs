use crate::common::*;
use decisionnce::Tensor;
use decisionnce::ops::embedding::cpu;

fn ids(seed: u64, n: usize, vocab: usize) -> Vec<u32> {
    random(seed, n, 0.0, vocab as f32).iter().map(|v| (*v as u32).min(vocab as u32 - 1)).collect()
}

#[test]
fn embedding_forward_and_backward_match_reference() {
    // Few ids in a small vocabulary repeat many times; the large case is the text tower's lookup.
    for (vocab, width, shape) in
        [(1, 1, vec![1]), (7, 17, vec![3, 5]), (3, 33, vec![2, 40]), (1000, 64, vec![2, 77])]
    {
        let n: usize = shape.iter().product();
        let table = random(vocab as u64, vocab * width, -1.0, 1.0);
        let tokens = ids(n as u64, n, vocab);
        let t = Tensor::parameter(&gpu(), &table, &[vocab, width]).unwrap();
        let out = t.embedding(&tokens, &shape).unwrap();
        let mut want_shape = shape.clone();
        want_shape.push(width);
        assert_eq!(out.shape(), want_shape.as_slice());
        let what = format!("embedding vocab {vocab} width {width} {shape:?}");
        assert_eq!(out.to_vec().unwrap(), cpu::embedding(&table, width, &tokens), "{what}");
        let g = random(3, n * width, -1.0, 1.0);
        out.backward_with(&upload(&g, out.shape())).unwrap();
        let want = cpu::embedding_backward(&g, width, &tokens, vocab);
        assert_close(&format!("{what} d table"), &t.grad().unwrap().to_vec().unwrap(), &want, 1e-5, 1e-5);
    }
}

#[test]
fn embedding_backward_matches_finite_differences() {
    let tokens = [1u32, 3, 1, 1, 0, 3];
    check_gradients(
        "embedding",
        &[(random(1, 4 * 3, -1.0, 1.0), vec![4, 3])],
        &|t| t[0].embedding(&tokens, &[2, 3]),
        1e-2,
        1e-2,
    );
}

#[test]
fn embedding_of_no_ids_and_bad_ids() {
    let t = Tensor::parameter(&gpu(), &[1.0, 2.0, 3.0, 4.0], &[2, 2]).unwrap();
    let out = t.embedding(&[], &[0]).unwrap();
    assert_eq!(out.shape(), &[0, 2]);
    out.sum_all().unwrap().backward().unwrap();
    assert_eq!(t.grad().unwrap().to_vec().unwrap(), vec![0.0; 4]);
    let err = t.embedding(&[0, 2], &[2]).unwrap_err().to_string();
    assert!(err.contains("id 2") && err.contains("vocabulary of 2"), "{err}");
    assert!(t.embedding(&[0, 1], &[3]).unwrap_err().to_string().contains("3 elements"));
    assert!(upload(&[0.0; 8], &[2, 2, 2]).embedding(&[0], &[1]).is_err());
}

#[test]
fn gather_positions_matches_reference() {
    for (batch, len, width) in [(1, 1, 1), (3, 77, 17), (5, 5, 512)] {
        let x = random((batch * len) as u64, batch * len * width, -1.0, 1.0);
        let at = ids(7, batch, len);
        let t = Tensor::parameter(&gpu(), &x, &[batch, len, width]).unwrap();
        let out = t.gather_positions(&at).unwrap();
        assert_eq!(out.shape(), &[batch, width]);
        let what = format!("gather {batch}x{len}x{width}");
        assert_eq!(out.to_vec().unwrap(), cpu::gather_positions(&x, len, width, &at), "{what}");
        let g = random(8, batch * width, -1.0, 1.0);
        out.backward_with(&upload(&g, &[batch, width])).unwrap();
        let mut want = vec![0.0; batch * len * width];
        for b in 0..batch {
            want[(b * len + at[b] as usize) * width..][..width].copy_from_slice(&g[b * width..][..width]);
        }
        assert_eq!(t.grad().unwrap().to_vec().unwrap(), want, "{what} dx");
    }
}

#[test]
fn gather_positions_backward_and_errors() {
    check_gradients(
        "gather_positions",
        &[(random(2, 2 * 3 * 2, -1.0, 1.0), vec![2, 3, 2])],
        &|t| t[0].gather_positions(&[2, 0]),
        1e-2,
        1e-2,
    );
    let x = upload(&[0.0; 12], &[2, 3, 2]);
    assert!(x.gather_positions(&[0]).unwrap_err().to_string().contains("batch of 2"));
    assert!(x.gather_positions(&[0, 3]).unwrap_err().to_string().contains("past its length 3"));
    assert!(upload(&[0.0; 6], &[3, 2]).gather_positions(&[0, 0, 0]).is_err());
}

/// The f32 table gathered straight into f16 rows (each value rounded once), its gradient f32
/// summed from the f16 output gradient; gather_positions on f16 stays f16, forward and back.
#[test]
fn f16_embedding_and_gather_positions_match_reference() {
    use decisionnce::Dtype;
    if !f16_or_skip("f16_embedding_and_gather_positions_match_reference") {
        return;
    }
    let gpu = gpu();
    for (vocab, width, shape) in [
        (1, 1, vec![1]),
        (7, 17, vec![3, 5]),
        (3, 33, vec![2, 40]),
        (1000, 63, vec![1, 77]),
        (500, 64, vec![3, 77]),
    ] {
        let n: usize = shape.iter().product();
        let table = random(vocab as u64 + 11, vocab * width, -1.0, 1.0);
        let tokens = ids(n as u64 + 12, n, vocab);
        let t = Tensor::parameter(&gpu, &table, &[vocab, width]).unwrap();
        let out = t.embedding_as(&tokens, &shape, Dtype::F16).unwrap();
        let what = format!("f16 embedding vocab {vocab} width {width} {shape:?}");
        let want = cpu::embedding(&table, width, &tokens);
        assert_f16_close(&what, &out, &want, &vec![0.0; want.len()], 0);
        let g = round16(random(13, n * width, -1.0, 1.0));
        out.backward_with(&Tensor::from_slice_dtype(&gpu, &g, out.shape(), Dtype::F16).unwrap()).unwrap();
        let grad = t.grad().unwrap();
        assert_eq!(grad.dtype(), Dtype::F32, "{what} d table");
        let abs: Vec<f32> = g.iter().map(|v| v.abs()).collect();
        assert_f16_bound(
            &format!("{what} d table"),
            &grad.to_vec().unwrap(),
            &cpu::embedding_backward(&g, width, &tokens, vocab),
            &cpu::embedding_backward(&abs, width, &tokens, vocab),
            n,
            false,
        );
    }
    for (batch, len, width) in [(1, 1, 1), (3, 77, 17), (3, 5, 511)] {
        let x = round16(random((batch * len) as u64 + 14, batch * len * width, -1.0, 1.0));
        let at = ids(15, batch, len);
        let t =
            Tensor::from_slice_dtype(&gpu, &x, &[batch, len, width], Dtype::F16).unwrap().requires_grad_();
        let out = t.gather_positions(&at).unwrap();
        let what = format!("f16 gather {batch}x{len}x{width}");
        assert_eq!(out.dtype(), Dtype::F16, "{what}");
        assert_eq!(out.to_vec().unwrap(), cpu::gather_positions(&x, len, width, &at), "{what}");
        let g = round16(random(16, batch * width, -1.0, 1.0));
        out.backward_with(&Tensor::from_slice_dtype(&gpu, &g, &[batch, width], Dtype::F16).unwrap()).unwrap();
        let mut want = vec![0.0; batch * len * width];
        for b in 0..batch {
            want[(b * len + at[b] as usize) * width..][..width].copy_from_slice(&g[b * width..][..width]);
        }
        let grad = t.grad().unwrap();
        assert_eq!(grad.dtype(), Dtype::F16, "{what} dx");
        assert_eq!(grad.to_vec().unwrap(), want, "{what} dx");
    }
    // The table stays an f32 parameter.
    let t16 = Tensor::from_slice_dtype(&gpu, &[0.0; 4], &[2, 2], Dtype::F16).unwrap();
    let err = t16.embedding_as(&[0], &[1], Dtype::F16).unwrap_err().to_string();
    assert!(err.contains("f32"), "{err}");
}
