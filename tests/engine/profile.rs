//! Step profiles (`bench train --profile`): every dispatch of the step is counted under one
//! family, the families' times add up to no more than the step, and `--json` has its fields.
//! Each test opens its own device, since a profile counts everything recorded on its device and
//! the other tests share theirs. No speed is asserted.

use decisionnce::bench::profile::{ProfileConfig, StepProfile};
use decisionnce::bench::train::{TrainBenchConfig, profile_train_steps, train_steps};
use decisionnce::decisionnce::Variant;
use decisionnce::gpu::ProfileTiming;
use decisionnce::{Error, Gpu, Tensor};

fn config() -> TrainBenchConfig {
    TrainBenchConfig {
        model: "tiny".into(),
        batch: 4,
        micro_batch: 2,
        frames: 2,
        variant: Variant::T,
        baseline: None,
        warmup: 1,
        steps: 2,
        loss_scale: Default::default(),
        precision: Default::default(),
    }
}

fn json_lines(p: &StepProfile) -> Vec<serde_json::Value> {
    p.to_json_lines().iter().map(|l| serde_json::from_str(l).expect("a JSON line")).collect()
}

#[test]
fn a_step_profile_counts_every_dispatch_of_the_step_under_one_family() {
    let gpu = Gpu::from_env().unwrap();
    let cfg = config();
    let plain = train_steps(&gpu, &cfg).unwrap();
    for wall_clock in [false, true] {
        let p = profile_train_steps(&gpu, &cfg, ProfileConfig { wall_clock, ..Default::default() }).unwrap();
        let want = if wall_clock || !gpu.has_timestamps() {
            ProfileTiming::Wall
        } else {
            ProfileTiming::GpuTimestamps
        };
        assert_eq!(p.timing, want);
        let counted: u64 = p.families.iter().map(|f| f.dispatches).sum();
        assert_eq!(
            counted as f64, plain.dispatches_per_step,
            "{wall_clock}: families against the plain step"
        );
        assert_eq!(
            p.dispatches_per_step, plain.dispatches_per_step,
            "{wall_clock}: the profiled step's count"
        );
        if want == ProfileTiming::GpuTimestamps {
            assert_eq!(p.submits_per_step, plain.submits_per_step, "timestamps add no submit");
        }
        for f in &p.families {
            assert!(f.dispatches > 0 && f.runs > 0 && f.runs <= f.dispatches, "{f:?}");
            assert!(f.ms.is_finite() && f.ms >= 0.0, "{f:?}");
        }
        for family in ["matmul", "conv2d", "batchnorm", "elementwise", "optim", "infonce"] {
            assert!(p.families.iter().any(|f| f.family == family), "{family} ran: {:?}", p.families);
        }
        // The families' runs lie inside the step; on the software adapter (the device is the CPU
        // the step runs on) and on the wall clock they cover most of it.
        let (sum, step) = (p.family_ms(), p.step_ms);
        assert!(sum > 0.0 && sum <= 1.1 * step + 1.0, "{wall_clock}: families {sum} ms, step {step} ms");
        if wall_clock || gpu.is_software() {
            assert!(sum >= 0.5 * step, "{wall_clock}: families {sum} ms of a {step} ms step");
        }

        let lines = json_lines(&p);
        assert_eq!(lines.len(), p.families.len() + 1);
        for v in &lines {
            for key in [
                "kernel",
                "shape",
                "family",
                "dispatches",
                "runs",
                "ms",
                "share",
                "bytes_read",
                "bytes_written",
                "gbps",
                "flops",
                "gflops",
                "steps",
                "adapter",
                "timing",
            ] {
                assert!(!v[key].is_null(), "{key} in {v}");
            }
            let timing = if want == ProfileTiming::Wall { "wall" } else { "gpu-timestamps" };
            assert_eq!(v["timing"], timing);
        }
        let total = lines.last().unwrap();
        assert_eq!(total["family"], "total");
        assert_eq!(total["dispatches"].as_u64(), Some(counted));
        for key in ["step_ms", "unattributed_ms", "dispatches_per_step", "submits_per_step"] {
            assert!(total[key].is_number(), "{key} in {total}");
        }
        // The total's GFLOP/s is over the time of the rows that declared FLOPs, as each row's is.
        let rows = &lines[..lines.len() - 1];
        let flops: u64 = rows.iter().map(|v| v["flops"].as_u64().unwrap()).sum();
        let gemm_ms: f64 =
            rows.iter().filter(|v| v["flops"].as_u64() > Some(0)).map(|v| v["ms"].as_f64().unwrap()).sum();
        assert!(flops > 0 && total["flops"].as_u64() == Some(flops), "{total}");
        if gemm_ms > 0.0 {
            let want = flops as f64 / (gemm_ms * 1e-3) / 1e9;
            let got = total["gflops"].as_f64().unwrap();
            assert!((got - want).abs() <= 1e-9 * want.max(1.0), "{got} against {want}");
        }
        assert!(p.to_table().contains("all families"));
    }
}

#[test]
fn profiles_do_not_nest_and_must_be_open_to_close() {
    let gpu = Gpu::from_env().unwrap();
    assert!(matches!(gpu.end_profile(), Err(Error::Gpu(_))));
    gpu.begin_profile(true).unwrap();
    assert!(matches!(gpu.begin_profile(true), Err(Error::Gpu(_))));
    let empty = gpu.end_profile().unwrap();
    assert_eq!(empty.dispatches(), 0);
    // The device is usable after the profile closes.
    let t = decisionnce::Tensor::from_slice(&gpu, &[1.0, -2.0], &[2]).unwrap();
    assert_eq!(t.relu().unwrap().to_vec().unwrap(), vec![1.0, 0.0]);
}

/// Per kernel, the rows name program variants and entry points, each under its family, and add
/// up to the per-family profile's dispatches family by family.
#[test]
fn a_per_kernel_profile_splits_each_family_into_its_kernels() {
    use decisionnce::gpu::ProfileGrain;
    let gpu = Gpu::from_env().unwrap();
    let cfg = config();
    let families = profile_train_steps(&gpu, &cfg, ProfileConfig::default()).unwrap();
    let kernels =
        profile_train_steps(&gpu, &cfg, ProfileConfig { grain: ProfileGrain::Kernel, ..Default::default() })
            .unwrap();
    assert!(kernels.families.len() > families.families.len(), "more kernels than families");
    let mut names = std::collections::HashSet::new();
    for k in &kernels.families {
        let name = k.kernel.as_deref().expect("a kernel row names its kernel");
        assert!(name.contains("::"), "{name}: program and entry point");
        assert!(names.insert(name.to_string()), "{name} has one row");
        assert!(k.runs > 0 && k.runs <= k.dispatches, "{k:?}");
    }
    for f in &families.families {
        assert!(f.kernel.is_none());
        let split: u64 = kernels.families.iter().filter(|k| k.family == f.family).map(|k| k.dispatches).sum();
        assert_eq!(split, f.dispatches, "{}: its kernels' dispatches", f.family);
    }
    let table = kernels.to_table();
    assert!(table.contains("all kernels") && table.contains("::"), "{table}");
    let lines = json_lines(&kernels);
    assert!(lines[..lines.len() - 1].iter().all(|v| v["kernel_name"].is_string()));
}

/// The GEMM-shaped launches declare their arithmetic to the profile: a matmul 2 m n k FLOPs, and
/// each of a convolution's three passes (forward, data and weight gradients) 2 per multiply-add
/// of the forward, on awkward shapes with a stride of 2; the memory-bound families declare none.
#[test]
fn a_profile_counts_the_flops_of_matmuls_and_convolutions() {
    use decisionnce::ops::conv2d::{Conv2dGeometry, Conv2dOptions};
    let gpu = Gpu::from_env().unwrap();
    let flops_of = |p: &decisionnce::gpu::KernelProfile, family: &str| -> u64 {
        p.families.iter().filter(|f| f.family == family).map(|f| f.flops).sum()
    };

    let (m, k, n) = (37, 53, 29);
    let a = Tensor::from_slice(&gpu, &vec![0.5; m * k], &[m, k]).unwrap();
    let b = Tensor::from_slice(&gpu, &vec![0.25; k * n], &[k, n]).unwrap();
    gpu.begin_profile(false).unwrap();
    let c = a.matmul(&b).unwrap();
    let p = gpu.end_profile().unwrap();
    assert_eq!(c.shape(), &[m, n]);
    assert_eq!(flops_of(&p, "matmul"), (2 * m * n * k) as u64, "{:?}", p.families);

    let (xs, ws) = ([3, 5, 9, 11], [7, 5, 3, 3]);
    let opts = Conv2dOptions::new(2, 1);
    let macs = Conv2dGeometry::new(&xs, &ws, None, opts).unwrap().macs() as u64;
    let x = Tensor::parameter(&gpu, &vec![0.1; xs.iter().product()], &xs).unwrap();
    let w = Tensor::parameter(&gpu, &vec![-0.2; ws.iter().product()], &ws).unwrap();
    gpu.begin_profile(false).unwrap();
    x.conv2d(&w, None, opts).unwrap().sum_all().unwrap().backward().unwrap();
    let p = gpu.end_profile().unwrap();
    assert!(x.grad().is_some() && w.grad().is_some());
    for family in ["conv2d", "conv2d-data", "conv2d-weight"] {
        assert_eq!(flops_of(&p, family), 2 * macs, "{family}: {:?}", p.families);
    }
    let counted: u64 = p.families.iter().map(|f| f.flops).sum();
    assert_eq!(counted, 6 * macs, "only the convolution's passes declare FLOPs: {:?}", p.families);
}

/// By shape, one kernel at two launch shapes is two rows, each named by its problem as the
/// benchmarks write it (a matmul's batch x M x N x K and transposes, a convolution's geometry,
/// an elementwise op's output), FLOPs and dispatches landing in the row of their own launch;
/// per kernel the same launches share one row without a shape.
#[test]
fn a_profile_by_shape_splits_a_kernel_by_its_launches() {
    use decisionnce::gpu::{KernelProfile, ProfileGrain};
    use decisionnce::ops::conv2d::Conv2dOptions;
    let gpu = Gpu::from_env().unwrap();
    let ones = |shape: &[usize]| Tensor::from_slice(&gpu, &vec![0.5; shape.iter().product()], shape).unwrap();
    let (a, b) = (ones(&[37, 53]), ones(&[53, 29]));
    let (a2, b2) = (ones(&[3, 20, 10]), ones(&[3, 10, 13]));
    let x = ones(&[2, 3, 9, 11]);
    let w = ones(&[5, 3, 3, 3]);
    let run = |grain| -> KernelProfile {
        gpu.begin_profile_by(false, grain).unwrap();
        a.matmul(&b).unwrap();
        a2.matmul(&b2).unwrap();
        x.conv2d(&w, None, Conv2dOptions::new(2, 1)).unwrap().add(&ones(&[2, 5, 5, 6])).unwrap();
        gpu.end_profile().unwrap()
    };
    let shaped = run(ProfileGrain::Shape);
    let shapes: Vec<&str> = shaped.families.iter().filter_map(|f| f.shape.as_deref()).collect();
    let row = |shape: &str| {
        shaped
            .families
            .iter()
            .find(|f| f.shape.as_deref() == Some(shape))
            .unwrap_or_else(|| panic!("no {shape} in {shapes:?}"))
    };
    assert_eq!(row("37x29x53 nn").flops, 2 * 37 * 29 * 53);
    assert_eq!(row("3x20x13x10 nn").flops, 2 * 3 * 20 * 13 * 10);
    assert_eq!(row("37x29x53 nn").dispatches, 1);
    assert_eq!(row("2x3x9x11 k3 s2 p1 -> 5").family, "conv2d");
    assert_eq!(row("2x5x5x6").family, "elementwise");
    for f in &shaped.families {
        assert!(f.kernel.as_deref().is_some_and(|k| k.contains("::")), "{f:?}");
    }
    let table = decisionnce::bench::profile::StepProfile {
        kernel: "test".into(),
        shape: String::new(),
        adapter: gpu.adapter_description(),
        timing: shaped.timing,
        grain: ProfileGrain::Shape,
        steps: 1,
        step_ms: shaped.ms().max(1e-3),
        dispatches_per_step: shaped.dispatches() as f64,
        submits_per_step: 1.0,
        families: shaped.families.clone(),
    }
    .to_table();
    assert!(table.contains("kernel and launch shape") && table.contains("37x29x53 nn"), "{table}");

    // Per kernel the two matmuls (one program: the same transposes, no dimension a multiple of
    // 4, more rows than a subgroup) share a row, and no row has a shape.
    let kernels = run(ProfileGrain::Kernel);
    assert!(kernels.families.iter().all(|f| f.shape.is_none()), "{:?}", kernels.families);
    assert_eq!(kernels.dispatches(), shaped.dispatches());
    assert!(kernels.families.len() < shaped.families.len(), "{} rows per kernel", kernels.families.len());
}
