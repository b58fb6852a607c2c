use crate::common::*;
use decisionnce::Tensor;
use decisionnce::bench::{BenchConfig, measure};

#[test]
fn info_and_limits_are_reported() {
    let g = gpu();
    assert!(!g.adapter_description().is_empty());
    assert!(g.limits().max_storage_buffer_binding_size >= 1 << 20);
}

#[test]
fn a_tensor_over_the_binding_limit_is_an_error_not_a_panic() {
    let g = gpu();
    let limit = g.limits().max_storage_buffer_binding_size.min(g.limits().max_buffer_size);
    let too_many = (limit / 4 + 1) as usize;
    let err = Tensor::zeros(&g, &[too_many]).unwrap_err().to_string();
    assert!(err.contains("binding limit"), "{err}");
}

#[test]
fn bench_harness_reports_positive_times_and_json() {
    let g = gpu();
    let a = upload(&random(1, 64 * 64, -1.0, 1.0), &[64, 64]);
    let cfg = BenchConfig { warmup: 1, runs: 3, wall_clock: false };
    let r =
        measure(&g, "matmul", "64x64x64", Some(2.0 * 64f64.powi(3)), None, cfg, || a.matmul(&a).map(drop))
            .unwrap();
    assert!(r.median_ms > 0.0 && r.min_ms <= r.median_ms);
    let v: serde_json::Value = serde_json::from_str(&r.to_json()).unwrap();
    for key in ["kernel", "shape", "median_ms", "gflops", "adapter"] {
        assert!(v.get(key).is_some(), "missing {key} in {v}");
    }
    let wall = measure(&g, "matmul", "64", None, Some(1.0), BenchConfig { wall_clock: true, ..cfg }, || {
        a.matmul(&a).map(drop)
    })
    .unwrap();
    assert!(wall.gbps().unwrap() > 0.0);
}

#[test]
fn params_of_the_wrong_size_are_an_error_naming_the_kernel() {
    let g = gpu();
    let k = g.kernel(decisionnce::ops::shader("matmul_tiled"), "matmul").unwrap();
    // matmul's Params is 10 words: 40 bytes.
    let err = g.dispatch(&k, &[0u8; 28], &[], [1, 1, 1]).unwrap_err().to_string();
    assert!(err.contains("matmul_tiled::matmul") && err.contains("28") && err.contains("40"), "{err}");
    let err = g.dispatch(&k, &[0u8; 48], &[], [1, 1, 1]).unwrap_err().to_string();
    assert!(err.contains("matmul_tiled::matmul") && err.contains("48"), "{err}");
    // The right size passes the check (and the launch then fails on its missing storage).
    let err = g.dispatch(&k, &[0u8; 40], &[], [1, 1, 1]).unwrap_err().to_string();
    assert!(err.contains("uses binding 1"), "{err}");
}
