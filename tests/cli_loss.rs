//! `decisionnce loss` end to end: a valid file gives the objective's outputs; malformed input is
//! a clear error and exit code 1 (checked before any device is opened).

use decisionnce::decisionnce::objective::cpu;
use decisionnce::decisionnce::{Objective, Variant};
use decisionnce::io::{TensorFile, write_f32};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// A directory of this test's own (the tests run in parallel).
fn scratch(test: &str) -> PathBuf {
    let dir = std::path::Path::new(env!("CARGO_TARGET_TMPDIR"))
        .join(format!("decisionnce-cli-loss-{}-{test}", std::process::id()));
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

#[test]
fn scaled_inputs_give_the_float64_loss() {
    let dir = scratch("scaled");
    let (b, f, d) = (8, 2, 6);
    for (scale, variant, v) in [(1e30f32, "t", Variant::T), (1e-30, "t", Variant::T), (1e30, "p", Variant::P)]
    {
        let visual: Vec<f32> = values(b * f * d, 7).iter().map(|x| x * scale).collect();
        let text: Vec<f32> = values(b * d, 8).iter().map(|x| x * scale).collect();
        let input = dir.join(format!("scaled-{scale:e}-{variant}.safetensors"));
        write_f32(&input, &[("visual", &[b, f, d], &visual), ("text", &[b, d], &text)], &[]).unwrap();
        let out = dir.join(format!("out-{scale:e}-{variant}.safetensors"));
        let r = run_file(&input, variant, &out, &["--frames-check"]);
        let what = format!("{variant} x{scale:e}");
        assert!(r.status.success(), "{what}: {}", String::from_utf8_lossy(&r.stderr));
        let want = cpu::objective(&Objective::new(v).with_frames(f), &visual, &text, b, f, d).loss;
        let (loss, _) = TensorFile::open(&out).unwrap().f32("loss").unwrap();
        assert!((loss[0] as f64 - want).abs() < 1e-4 * want.max(1.0), "{what}: {} vs {want}", loss[0]);
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn non_finite_or_zero_rows_are_refused_by_name() {
    let dir = scratch("rows");
    let (b, f, d) = (3, 2, 4);
    let visual = values(b * f * d, 9);
    let text = values(b * d, 10);
    let mut nan_visual = visual.clone();
    nan_visual[3 * d + 1] = f32::NAN;
    let mut inf_text = text.clone();
    inf_text[d] = f32::INFINITY;
    let mut zero_text = text.clone();
    zero_text[2 * d..].iter_mut().for_each(|x| *x = 0.0);
    let cases = [
        ("nan", &nan_visual, &text, "t", "visual row 3 (segment 1, frame 1) holds NaN"),
        ("inf", &visual, &inf_text, "p", "text row 1 holds inf"),
        ("zero", &visual, &zero_text, "clip", "text row 2 is all zero"),
    ];
    let out = dir.join("never.safetensors");
    for (name, v, t, variant, wanted) in cases {
        let input = dir.join(format!("{name}.safetensors"));
        write_f32(&input, &[("visual", &[b, f, d], v), ("text", &[b, d], t)], &[]).unwrap();
        let r = run_file(&input, variant, &out, &[]);
        let stderr = String::from_utf8_lossy(&r.stderr);
        assert_eq!(r.status.code(), Some(1), "{name}: stderr {stderr}");
        assert!(stderr.contains(wanted), "{name}: stderr should say '{wanted}': {stderr}");
        assert!(!out.exists(), "{name}: no output on error");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn out_equal_to_input_is_refused() {
    let dir = scratch("same");
    let (b, f, d) = (2, 2, 4);
    let input = dir.join("in.safetensors");
    write_f32(
        &input,
        &[("visual", &[b, f, d], &values(b * f * d, 11)), ("text", &[b, d], &values(b * d, 12))],
        &[],
    )
    .unwrap();
    let before = std::fs::read(&input).unwrap();
    let other_spelling = dir.join(".").join("in.safetensors");
    let link = dir.join("link.safetensors");
    std::fs::hard_link(&input, &link).unwrap();
    for out in [input.clone(), other_spelling, link] {
        let r = run_file(&input, "t", &out, &[]);
        let stderr = String::from_utf8_lossy(&r.stderr);
        assert_eq!(r.status.code(), Some(1), "{}: stderr {stderr}", out.display());
        assert!(stderr.contains("refusing to overwrite an input"), "{stderr}");
        assert_eq!(std::fs::read(&input).unwrap(), before, "the input is untouched");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn unknown_variant_lists_the_accepted_names() {
    let r = run(&["--input", "x.safetensors", "--variant", "foo", "--out", "y.safetensors"]);
    let stderr = String::from_utf8_lossy(&r.stderr);
    assert_ne!(r.status.code(), Some(0));
    assert!(stderr.contains("expected one of decisionnce-t, t, decisionnce-p, p, clip"), "{stderr}");
}

/// `loss --variant vip|liv` on the PyTorch fixtures gives PyTorch's loss and gradients.
#[test]
fn baseline_variants_match_the_pytorch_fixtures() {
    let dir = scratch("baselines");
    let fixtures = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures");
    for (variant, n, text) in [("vip", "3", false), ("liv", "0", true), ("liv", "3", true)] {
        let input = fixtures.join(format!("baseline_{variant}_n{n}.safetensors"));
        let out = dir.join(format!("{variant}-{n}.safetensors"));
        let r = run_file(&input, variant, &out, &["--negatives", n]);
        assert!(r.status.success(), "{variant}: {}", String::from_utf8_lossy(&r.stderr));
        let (want, got) = (TensorFile::open(&input).unwrap(), TensorFile::open(&out).unwrap());
        assert_eq!(got.names().contains(&"grad_text".to_string()), text, "{variant}: grad_text written");
        for key in ["loss", "grad_visual", "grad_text"].into_iter().filter(|k| text || *k != "grad_text") {
            let (w, _) = want.f64(key).unwrap();
            let (g, _) = got.f32(key).unwrap();
            let scale = w.iter().fold(1e-3f64, |m, x| m.max(x.abs()));
            for (a, b) in g.iter().zip(&w) {
                assert!((*a as f64 - b).abs() <= 1e-4 * scale, "{variant} {key}: {a} vs {b}");
            }
        }
    }
}

#[test]
fn baseline_variants_refuse_wrong_shapes_and_r3m() {
    let dir = scratch("baseline-shapes");
    let (b, d) = (3, 4);
    let input = dir.join("five.safetensors");
    let visual = values(b * 5 * d, 3);
    write_f32(
        &input,
        &[("visual", &[b, 5, d], &visual), ("text", &[b, d + 1], &values(b * (d + 1), 4))],
        &[],
    )
    .unwrap();
    let out = dir.join("out.safetensors");
    for (variant, needle) in
        [("vip", "visual must be [B, 4, D]"), ("liv", "text must be [B, D] = [3, 4]"), ("r3m", "reward head")]
    {
        let r = run_file(&input, variant, &out, &[]);
        let stderr = String::from_utf8_lossy(&r.stderr);
        assert_eq!(r.status.code(), Some(1), "{variant}: {stderr}");
        assert!(stderr.contains(needle), "{variant}: {stderr}");
        assert!(!out.exists());
    }
}
