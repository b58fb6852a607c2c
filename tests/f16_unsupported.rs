//! An adapter without SHADER_F16 (the GL software adapter here): f16 storage, the casts (and
//! assign_ across dtypes) and the sums (which cast to f32 first) work, since they need no f16 shaders, and every f16 kernel is a
//! clear error, not a bad shader.

use decisionnce::{AdapterChoice, Dtype, Gpu, Tensor};

#[test]
fn f16_kernels_say_they_need_shader_f16() {
    // Only the GL backend: its software adapter has no SHADER_F16. This binary opens no other
    // device, so setting the variable before the instance exists affects nothing else.
    unsafe { std::env::set_var("WGPU_BACKEND", "gl") };
    let Ok(gpu) = Gpu::new(AdapterChoice::Auto) else {
        eprintln!("no GL adapter here: nothing to check");
        return;
    };
    if gpu.supports_f16() {
        eprintln!("{} has SHADER_F16: nothing to check", gpu.adapter_description());
        return;
    }
    let values = [1.0, -2.5, 1.0 + 2f32.powi(-11)];
    let h = Tensor::from_slice_dtype(&gpu, &values, &[3], Dtype::F16).unwrap();
    assert_eq!(h.to_vec().unwrap(), [1.0, -2.5, 1.0]);
    assert_eq!(h.to_dtype(Dtype::F32).unwrap().to_vec().unwrap(), [1.0, -2.5, 1.0]);
    assert_eq!(h.sum_all().unwrap().to_vec().unwrap(), [-0.5]);
    let copy = Tensor::from_slice_dtype(&gpu, &[0.0; 3], &[3], Dtype::F16).unwrap();
    copy.assign_(&Tensor::from_slice(&gpu, &[0.5, 2.0, -1.0], &[3]).unwrap()).unwrap();
    assert_eq!(copy.to_vec().unwrap(), [0.5, 2.0, -1.0]);
    let m = h.reshape(&[1, 3]).unwrap();
    let results = [
        ("matmul", m.matmul(&m.reshape(&[3, 1]).unwrap()).map(drop)),
        ("exp", h.exp().map(drop)),
        (
            "conv2d",
            h.reshape(&[1, 1, 1, 3])
                .unwrap()
                .conv2d(&h.reshape(&[3, 1, 1, 1]).unwrap(), None, Default::default())
                .map(drop),
        ),
        ("batch_norm", {
            let x = Tensor::from_slice_dtype(&gpu, &[1.0, 2.0, 3.0, 4.0], &[2, 2], Dtype::F16).unwrap();
            let p = Tensor::from_slice(&gpu, &[1.0, 0.0], &[2]).unwrap();
            x.batch_norm(&p, &p.detach(), None, Default::default()).map(drop)
        }),
        ("avg_pool2d", h.reshape(&[1, 1, 1, 3]).unwrap().avg_pool2d(1).map(drop)),
        (
            "pool_tokens",
            h.reshape(&[1, 3, 1, 1])
                .unwrap()
                .pool_tokens(&Tensor::from_slice(&gpu, &[0.0; 6], &[2, 3]).unwrap())
                .map(drop),
        ),
    ];
    for (op, r) in results {
        let err = r.expect_err(op).to_string();
        assert!(err.contains("SHADER_F16"), "{op}: {err}");
    }
    // A model asked for f16 activations says so before any work (what `train --precision f16`,
    // `embed` and `reward` report here).
    let config = decisionnce::clip::ClipConfig::tiny();
    let mut model = decisionnce::clip::ClipModel::from_weights(
        &mut decisionnce::nn::RandomWeights::new(&gpu, 0),
        &config,
    )
    .unwrap();
    let err = model.set_precision(Dtype::F16).unwrap_err().to_string();
    assert!(err.contains("--precision f16") && err.contains("SHADER_F16"), "{err}");
    assert_eq!(model.precision(), Dtype::F32);
}
