//! The `decisionnce` binary: info, bench output format, and errors as exit status 1.

use std::process::Command;

fn run(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_decisionnce")).args(args).output().expect("binary runs")
}

/// The one JSON object a successful command printed (`what` names the command in a failure).
fn json_line(out: &std::process::Output, what: &str) -> serde_json::Value {
    assert!(out.status.success(), "{what}: {}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_str(String::from_utf8_lossy(&out.stdout).trim()).unwrap()
}

#[test]
fn info_lists_adapters_features_and_limits() {
    let out = run(&["info"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let text = String::from_utf8_lossy(&out.stdout);
    for needle in [
        "adapters found",
        "chosen",
        "SHADER_F16",
        "SUBGROUP",
        "TIMESTAMP_QUERY",
        "max_storage_buffer_binding_size",
        "precisions: f32",
        "cooperative matrices:",
    ] {
        assert!(text.contains(needle), "missing {needle} in:\n{text}");
    }
}

#[test]
fn bench_matmul_json_has_the_documented_fields() {
    let out = run(&[
        "bench", "matmul", "--m", "33", "--n", "17", "--k", "9", "--runs", "2", "--warmup", "1", "--json",
    ]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let line = String::from_utf8_lossy(&out.stdout);
    let v: serde_json::Value = serde_json::from_str(line.trim()).expect("one JSON object");
    assert_eq!(v["kernel"].as_str().unwrap().split('/').next(), Some("matmul"));
    assert_eq!(v["shape"], "33x17x9 nn");
    assert!(v["median_ms"].as_f64().unwrap() > 0.0);
    assert!(v["gflops"].as_f64().unwrap() > 0.0);
    assert!(v["adapter"].is_string());
}

/// `bench clip --profile --json` of the tiny text tower, one step, with `extra` arguments.
fn tiny_text_profile(extra: &[&str]) -> std::process::Output {
    let mut args = vec![
        "bench",
        "clip",
        "--model",
        "tiny",
        "--tower",
        "text",
        "--batch",
        "1",
        "--profile",
        "--runs",
        "1",
        "--warmup",
        "0",
        "--json",
    ];
    args.extend_from_slice(extra);
    run(&args)
}

/// A successful run's stdout as one JSON object per line.
fn json_lines(out: &std::process::Output) -> Vec<serde_json::Value> {
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).expect("one JSON object per line"))
        .collect()
}

#[test]
fn bench_profile_json_has_one_line_per_family_and_a_total() {
    let lines = json_lines(&tiny_text_profile(&[]));
    let (total, families) = lines.split_last().expect("lines");
    assert_eq!(total["family"], "total");
    assert!(families.iter().any(|v| v["family"] == "matmul"), "{lines:?}");
    let sum: u64 = families.iter().map(|v| v["dispatches"].as_u64().unwrap()).sum();
    assert_eq!(Some(sum as f64), total["dispatches_per_step"].as_f64());
    for v in &lines {
        for key in
            ["kernel", "shape", "family", "dispatches", "ms", "share", "bytes_read", "bytes_written", "gbps"]
        {
            assert!(!v[key].is_null(), "{key} in {v}");
        }
        assert!(v["adapter"].is_string());
        assert!(["gpu-timestamps", "wall"].contains(&v["timing"].as_str().unwrap()));
    }
}

#[test]
fn bench_profile_by_shape_names_each_launch() {
    let lines = json_lines(&tiny_text_profile(&["--profile-by", "shape"]));
    let matmuls: Vec<&serde_json::Value> = lines.iter().filter(|v| v["family"] == "matmul").collect();
    assert!(!matmuls.is_empty(), "{lines:?}");
    for v in matmuls {
        let shape = v["launch_shape"].as_str().unwrap_or_else(|| panic!("a matmul row names its shape: {v}"));
        assert!([" nn", " nt", " tn", " tt"].iter().any(|t| shape.ends_with(t)), "{shape}");
        assert!(v["kernel_name"].as_str().unwrap().contains("::"), "{v}");
    }
    let out = tiny_text_profile(&["--profile-by", "layer"]);
    assert_ne!(out.status.code(), Some(0));
    assert!(String::from_utf8_lossy(&out.stderr).contains("family, kernel or shape"));
}

#[test]
fn bench_dispatch_reports_overhead() {
    let out = run(&["bench", "dispatch", "--count", "50", "--json"]);
    let v = json_line(&out, "");
    assert!(v["record_us_per_dispatch"].as_f64().unwrap() > 0.0);
}

#[test]
fn bad_input_is_an_error_with_status_1() {
    let out = run(&["bench", "matmul", "--m", "4"]);
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("--m, --n, --k"));
    let out = run(&["--adapter", "tpu", "info"]);
    assert_ne!(out.status.code(), Some(0));
    assert!(String::from_utf8_lossy(&out.stderr).contains("tpu"));
}

#[test]
fn train_refuses_to_mix_runs_in_one_folder() {
    let dir = std::path::Path::new(env!("CARGO_TARGET_TMPDIR"))
        .join(format!("decisionnce-cli-train-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(dir.join("step-00000007.safetensors"), b"").unwrap();
    let out = run(&["train", "--out", dir.to_str().unwrap(), "--steps", "1"]);
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("--resume") && err.contains("step-00000007"), "{err}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn train_rejects_bad_settings_before_any_work() {
    let dir = std::path::Path::new(env!("CARGO_TARGET_TMPDIR"))
        .join(format!("decisionnce-cli-train-bad-{}", std::process::id()));
    let out_dir = dir.to_str().unwrap();
    for (flag, value, needle) in [
        ("--crop-scale", "1.5", "crop scale"),
        ("--brightness", "-1", "brightness"),
        ("--logit-scale", "0", "logit scale"),
        ("--frames", "3", "even number of frames"),
    ] {
        let loss = if flag == "--frames" { "decisionnce-p" } else { "decisionnce-t" };
        let setting = format!("{flag}={value}");
        let out = run(&["train", "--out", out_dir, "--steps", "1", "--loss", loss, &setting]);
        assert_eq!(out.status.code(), Some(1), "{flag} {value}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(needle), "{flag} {value}: {err}");
    }
    assert!(!dir.join("metrics.jsonl").exists(), "nothing was started");
}

#[test]
fn bench_precision_f16_names_the_variant_and_is_refused_where_missing() {
    let out = run(&[
        "bench",
        "matmul",
        "--m",
        "33",
        "--n",
        "17",
        "--k",
        "9",
        "--runs",
        "2",
        "--warmup",
        "1",
        "--json",
        "--precision",
        "f16",
    ]);
    let v = json_line(&out, "");
    let kernel = v["kernel"].as_str().unwrap();
    assert!(kernel.starts_with("matmul/") && kernel.ends_with("/f16"), "{kernel}");
    assert!(v["gflops"].as_f64().unwrap() > 0.0);
    let out = run(&[
        "bench",
        "conv2d",
        "--cin",
        "3",
        "--cout",
        "5",
        "--hw",
        "6",
        "--kernel",
        "3",
        "--runs",
        "1",
        "--warmup",
        "0",
        "--json",
        "--precision",
        "f16",
        "--backward",
    ]);
    let kernels: Vec<String> =
        json_lines(&out).iter().map(|v| v["kernel"].as_str().unwrap().to_string()).collect();
    assert!(kernels.len() == 2 && kernels.iter().all(|k| k.ends_with("/f16")), "{kernels:?}");
    // Every kernel benchmark names its f16 variant, at a small shape each.
    let small: [&[&str]; 5] = [
        &["softmax", "--rows", "5", "--width", "7", "--backward"],
        &["layernorm", "--rows", "5", "--width", "7", "--backward"],
        &["attention", "--batch", "1", "--heads", "2", "--len", "5", "--dim", "8", "--backward"],
        &["batchnorm", "--batch", "2", "--channels", "3", "--hw", "5", "--backward"],
        &["avgpool", "--batch", "1", "--channels", "3", "--hw", "6"],
    ];
    for args in small {
        let mut all = vec!["bench"];
        all.extend(args);
        all.extend(["--runs", "1", "--warmup", "0", "--json", "--precision", "f16"]);
        let out = run(&all);
        let v = json_line(&out, &format!("{args:?}"));
        assert!(v["kernel"].as_str().unwrap().ends_with("/f16"), "{args:?}: {v}");
    }
    let out = run(&["bench", "infonce", "--batch", "4", "--dim", "8", "--precision", "f16"]);
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("--precision f16 does not apply here: the objective runs in f32"), "{err}");
    let out = run(&["bench", "matmul", "--precision", "bf16"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("expected f32 or f16"));
}

/// `bench attention --layout` times the fused kernels on each layout the model uses (its shape
/// label names a layout other than heads-major), and refuses the unfused composition on one and a
/// packed cross-attention.
#[test]
fn bench_attention_times_each_layout() {
    for layout in ["heads-major", "token-major", "packed"] {
        let args = ["bench", "attention", "--batch", "2", "--heads", "2", "--len", "5", "--dim", "8"];
        let mut all = args.to_vec();
        all.extend(["--backward", "--layout", layout, "--runs", "1", "--warmup", "0", "--json"]);
        let v = json_line(&run(&all), &format!("{all:?}"));
        let shape = v["shape"].as_str().unwrap();
        assert_eq!(shape.ends_with(layout), layout != "heads-major", "{shape}");
        assert!(v["kernel"].as_str().unwrap().ends_with("+backward"), "{v}");
    }
    for (extra, want) in [
        (&["--layout", "token-major", "--unfused"][..], "heads-major layout only"),
        (&["--layout", "packed", "--keys", "3"][..], "--keys must equal --len"),
        (&["--layout", "sideways"][..], "expected heads-major, token-major or packed"),
    ] {
        let mut all = vec!["bench", "attention", "--batch", "1", "--heads", "1", "--len", "4", "--dim", "4"];
        all.extend(extra);
        let out = run(&all);
        assert!(!out.status.success(), "{all:?}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(want), "{all:?}: {err}");
    }
}

/// `bench batchnorm --fused` times each fused train-mode chain forward and backward (its name
/// says which), and refuses eval mode, an unknown chain and a shape the pooling passes cannot take.
#[test]
fn bench_batchnorm_times_the_fused_chains() {
    for fused in ["relu-pool", "pair"] {
        for backward in [false, true] {
            let mut args =
                vec!["bench", "batchnorm", "--batch", "2", "--channels", "3", "--hw", "8", "--fused", fused];
            args.extend(["--runs", "1", "--warmup", "0", "--json"]);
            if backward {
                args.push("--backward");
            }
            let v = json_line(&run(&args), &format!("{args:?}"));
            let kernel = v["kernel"].as_str().unwrap();
            assert!(kernel.ends_with(&format!("/{fused}")), "{kernel}");
            assert_eq!(kernel.starts_with("batchnorm-backward/"), backward, "{kernel}");
            assert!(v["gbps"].as_f64().unwrap() > 0.0, "{v}");
            // The switch that runs the model's unfused paths for comparison leaves an explicitly
            // fused benchmark as it is.
            let out = Command::new(env!("CARGO_BIN_EXE_decisionnce"))
                .args(&args)
                .env("DECISIONNCE_FUSION", "off")
                .output()
                .expect("binary runs");
            let v = json_line(&out, &format!("DECISIONNCE_FUSION=off {args:?}"));
            assert_eq!(v["kernel"].as_str(), Some(kernel));
        }
    }
    for (args, says) in [
        (&["--fused", "pair", "--eval"][..], "drop --eval"),
        (&["--fused", "nope"], "expected relu-pool or pair"),
        (&["--fused", "relu-pool", "--batch", "2", "--channels", "3", "--hw", "7"], "H even"),
    ] {
        let mut all = vec!["bench", "batchnorm", "--runs", "1", "--warmup", "0"];
        all.extend(args);
        let out = run(&all);
        assert!(!out.status.success(), "{args:?}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(says), "{args:?}: {err}");
    }
}

/// `bench train --loss-scale` times the scaled step (its name says so) and refuses a scale that
/// is not one before any work.
#[test]
fn bench_train_times_a_loss_scaled_step() {
    let out = run(&[
        "bench",
        "train",
        "--batch",
        "2",
        "--loss-scale",
        "dynamic",
        "--runs",
        "1",
        "--warmup",
        "0",
        "--json",
    ]);
    let v = json_line(&out, "");
    assert!(v["shape"].as_str().unwrap().ends_with("loss-scale dynamic"), "{v}");
    assert!(v["median_ms"].as_f64().unwrap() > 0.0, "{v}");
    let bad = run(&["bench", "train", "--loss-scale", "-1"]);
    assert_eq!(bad.status.code(), Some(1), "{}", String::from_utf8_lossy(&bad.stderr));
    assert!(String::from_utf8_lossy(&bad.stderr).contains("--loss-scale"));
}
