//! `decisionnce loss` end to end: a valid file gives the objective's outputs; malformed input is
//! a clear error and exit code 1 (checked before any device is opened).

use decisionnce::decisionnce::objective::cpu;
use decisionnce::decisionnce::{Objective, Variant};
use decisionnce::io::{TensorFile, write_f32};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// A directory of this test's own (the tests run in parallel).
fn scratch(test: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("decisionnce-cli-loss-{}-{test}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn values(n: usize, seed: u32) -> Vec<f32> {
    // A small deterministic spread of values; no randomness needed here.
    (0..n)
        .map(|i| (((i as u32 * 2654435761u32) ^ seed.wrapping_mul(40503)) % 2001) as f32 / 1000.0 - 1.0)
        .collect()
}

fn run(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_decisionnce")).arg("loss").args(args).output().unwrap()
}

fn run_file(input: &Path, variant: &str, out: &Path, extra: &[&str]) -> Output {
    let mut args =
        vec!["--input", input.to_str().unwrap(), "--variant", variant, "--out", out.to_str().unwrap()];
    args.extend_from_slice(extra);
    run(&args)
}

#[test]
fn loss_writes_the_objective_and_its_gradients() {
    let dir = scratch("ok");
    let (b, f, d) = (5, 4, 7);
    let visual = values(b * f * d, 1);
    let text = values(b * d, 2);
    let input = dir.join("ok.safetensors");
    write_f32(&input, &[("visual", &[b, f, d], &visual), ("text", &[b, d], &text)], &[]).unwrap();
    for (variant, v) in [("t", Variant::T), ("p", Variant::P), ("clip", Variant::Clip)] {
        let out = dir.join(format!("out-{variant}.safetensors"));
        let r = run_file(&input, variant, &out, &["--logit-scale", "20", "--frames-check"]);
        let stdout = String::from_utf8_lossy(&r.stdout);
        assert!(r.status.success(), "{variant}: {}\n{stdout}", String::from_utf8_lossy(&r.stderr));
        assert!(stdout.contains("frames:"), "{stdout}");
        let file = TensorFile::open(&out).unwrap();
        let want =
            cpu::objective(&Objective::new(v).with_frames(f).with_logit_scale(20.0), &visual, &text, b, f, d);
        let (loss, shape) = file.f32("loss").unwrap();
        assert!(shape.is_empty(), "loss is a scalar, got {shape:?}");
        assert!(
            (loss[0] as f64 - want.loss).abs() < 1e-4 * want.loss.abs().max(1.0),
            "{variant}: {loss:?} vs {}",
            want.loss
        );
        assert_eq!(file.shape("reward").unwrap(), [b, b]);
        assert_eq!(file.shape("grad_visual").unwrap(), [b, f, d]);
        assert_eq!(file.shape("grad_text").unwrap(), [b, d]);
        let (gv, _) = file.f32("grad_visual").unwrap();
        let err = gv.iter().zip(&want.grad_visual).fold(0.0f64, |m, (&a, &w)| m.max((a as f64 - w).abs()));
        assert!(err < 1e-4, "{variant}: grad_visual off by {err}");
        assert_eq!(file.metadata("variant").as_deref(), Some(variant));
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn malformed_input_exits_1_with_a_clear_error() {
    let dir = scratch("malformed");
    let out = dir.join("never.safetensors");
    let write = |name: &str, tensors: &[(&str, &[usize], &[f32])]| {
        let path = dir.join(name);
        write_f32(&path, tensors, &[]).unwrap();
        path
    };
    let v = values(3 * 2 * 4, 3);
    let t = values(3 * 4, 4);
    let garbage = dir.join("garbage.safetensors");
    std::fs::write(&garbage, b"this is not a tensor file").unwrap();
    let f64_text = dir.join("f64.safetensors");
    {
        use safetensors::tensor::{Dtype, TensorView, serialize};
        let vb: Vec<u8> = v.iter().flat_map(|x| x.to_le_bytes()).collect();
        let tb: Vec<u8> = t.iter().flat_map(|&x| (x as f64).to_le_bytes()).collect();
        let views = vec![
            ("visual", TensorView::new(Dtype::F32, vec![3, 2, 4], &vb).unwrap()),
            ("text", TensorView::new(Dtype::F64, vec![3, 4], &tb).unwrap()),
        ];
        std::fs::write(&f64_text, serialize(views, None).unwrap()).unwrap();
    }
    let cases: Vec<(PathBuf, &str, &str)> = vec![
        (write("no_text.safetensors", &[("visual", &[3, 2, 4], &v)]), "t", "no tensor named 'text'"),
        (write("no_visual.safetensors", &[("text", &[3, 4], &t)]), "t", "no tensor named 'visual'"),
        (
            write("rank.safetensors", &[("visual", &[6, 4], &v[..24]), ("text", &[3, 4], &t)]),
            "t",
            "must be [B, F, D]",
        ),
        (
            write("text_rank.safetensors", &[("visual", &[3, 2, 4], &v), ("text", &[12], &t)]),
            "t",
            "must be [B, D]",
        ),
        (
            write("batch.safetensors", &[("visual", &[3, 2, 4], &v), ("text", &[2, 4], &t[..8])]),
            "p",
            "batch sizes differ",
        ),
        (
            write("width.safetensors", &[("visual", &[3, 2, 4], &v), ("text", &[3, 5], &values(15, 6))]),
            "t",
            "embedding widths differ",
        ),
        (
            write(
                "one_frame.safetensors",
                &[("visual", &[3, 1, 8], &v[..24]), ("text", &[3, 8], &values(24, 5))],
            ),
            "t",
            "at least 2 frames",
        ),
        (f64_text, "t", "must be F32"),
        (garbage, "t", "not a valid safetensors file"),
        (dir.join("does-not-exist.safetensors"), "t", "does-not-exist.safetensors"),
    ];
    for (input, variant, wanted) in cases {
        let r = run_file(&input, variant, &out, &[]);
        let stderr = String::from_utf8_lossy(&r.stderr);
        assert_eq!(r.status.code(), Some(1), "{}: expected exit 1, stderr: {stderr}", input.display());
        assert!(stderr.contains(wanted), "{}: stderr should mention '{wanted}': {stderr}", input.display());
    }
    assert!(!out.exists(), "no output file is written on error");
    // A bad logit scale is refused too.
    let ok = write("ok.safetensors", &[("visual", &[3, 2, 4], &v), ("text", &[3, 4], &t)]);
    let r = run_file(&ok, "t", &out, &["--logit-scale=-1"]);
    assert_eq!(r.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&r.stderr).contains("logit scale"));
    let _ = std::fs::remove_dir_all(&dir);
}
