//! `decisionnce embed` and `decisionnce reward` on the tiny CLIP fixture (tests/fixtures/clip_model/):
//! features equal to the library's and to PyTorch's, and clear errors with exit status 1.

use decisionnce::clip::{ClipModel, HostTensor, StateDict, Tokenizer, preprocess_file};
use decisionnce::decisionnce::reward::cpu;
use decisionnce::io::{TensorFile, write_f32};
use decisionnce::{Gpu, Tensor, no_grad};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::OnceLock;

const DIR: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/clip_model");
const IMAGE: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/clip_io/image_rgb.png");

fn run(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_decisionnce")).args(args).output().expect("binary runs")
}

fn ok(out: &Output) -> String {
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// Exit status 1 and a message holding every needle.
fn fails_with(out: &Output, needles: &[&str]) {
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    for n in needles {
        assert!(err.contains(n), "'{n}' not in: {err}");
    }
}

fn tmp(name: &str) -> PathBuf {
    let dir = std::path::Path::new(env!("CARGO_TARGET_TMPDIR"))
        .join(format!("decisionnce-cli-embed-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

fn gpu() -> Gpu {
    static GPU: OnceLock<Gpu> = OnceLock::new();
    GPU.get_or_init(|| Gpu::from_env().unwrap()).clone()
}

/// The tiny model with CLIP's full vocabulary (49408 random token embeddings), so real
/// tokenizer ids fit; written once as safetensors.
fn full_vocab_model() -> &'static Path {
    static PATH: OnceLock<PathBuf> = OnceLock::new();
    PATH.get_or_init(|| {
        let mut sd = StateDict::load(format!("{DIR}/tiny.safetensors")).unwrap();
        let n = 49408 * 64;
        let table = (0..n).map(|i| ((i * 7919 % 1000) as f32 / 1000.0 - 0.5) * 0.04).collect();
        sd.insert("token_embedding.weight", HostTensor::new(&[49408, 64], table).unwrap());
        let path = tmp("full_vocab.safetensors");
        sd.save_safetensors(&path).unwrap();
        path
    })
}

fn read(path: &Path, name: &str) -> (Vec<f32>, Vec<usize>) {
    TensorFile::open(path).unwrap().f32(name).unwrap()
}

fn close(what: &str, got: &[f32], want: &[f32], tol: f32) {
    assert_eq!(got.len(), want.len(), "{what}");
    for (i, (a, b)) in got.iter().zip(want).enumerate() {
        assert!((a - b).abs() <= tol * (1.0 + b.abs()), "{what}[{i}]: {a} vs {b}");
    }
}

#[test]
fn embed_pixels_gives_the_pytorch_features() {
    let exp = TensorFile::open(format!("{DIR}/expected.safetensors")).unwrap();
    let (pixels, shape) = exp.f32("pixels").unwrap();
    let input = tmp("pixels.safetensors");
    write_f32(&input, &[("pixel_values", &shape, &pixels)], &[]).unwrap();
    let out = tmp("pixels_out.safetensors");
    for ckpt in ["tiny.pth", "tiny_nested.pth"] {
        let ckpt = format!("{DIR}/{ckpt}");
        ok(&run(&[
            "embed",
            "--checkpoint",
            &ckpt,
            "--pixels",
            input.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ]));
        let (got, s) = read(&out, "image");
        assert_eq!(s, [2, 32]);
        close("image", &got, &exp.f32("image_eval").unwrap().0, 1e-4);
        assert!(TensorFile::open(&out).unwrap().f32("text").is_err(), "no text asked for");
    }
}

#[test]
fn embed_texts_and_images_match_the_library() {
    let ckpt = full_vocab_model();
    let out = tmp("both_out.safetensors");
    let texts = ["pick up the red cup", "Put the spoon in the bowl."];
    ok(&run(&[
        "embed",
        "--checkpoint",
        ckpt.to_str().unwrap(),
        "--text",
        texts[0],
        "--text",
        texts[1],
        "--image",
        IMAGE,
        "--image",
        IMAGE,
        "--out",
        out.to_str().unwrap(),
    ]));
    let g = gpu();
    let model = ClipModel::load(&g, ckpt).unwrap();
    let _ng = no_grad();
    let ids = Tokenizer::new().unwrap().encode_batch(&texts, false).unwrap();
    let (text, shape) = read(&out, "text");
    assert_eq!(shape, [2, 32]);
    close("text", &text, &model.encode_text(&ids).unwrap().to_vec().unwrap(), 1e-5);
    let px = preprocess_file(IMAGE, 64).unwrap();
    let want =
        model.encode_image(&Tensor::from_slice(&g, &px, &[1, 3, 64, 64]).unwrap()).unwrap().to_vec().unwrap();
    let (image, shape) = read(&out, "image");
    assert_eq!(shape, [2, 32]);
    close("image row 0", &image[..32], &want, 1e-5);
    close("image row 1", &image[32..], &want, 1e-5);
}

/// Each row of `got` within `rel` of the same row of `want`, relative to that row's norm.
fn rows_close(what: &str, got: &[f32], want: &[f32], width: usize, rel: f32) {
    assert_eq!(got.len(), want.len(), "{what}");
    for (r, (a, b)) in got.chunks(width).zip(want.chunks(width)).enumerate() {
        let diff = a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum::<f32>().sqrt();
        let norm = b.iter().map(|y| y * y).sum::<f32>().sqrt();
        assert!(diff <= rel * norm, "{what} row {r}: |f16 - f32| = {diff}, |f32| = {norm}");
    }
}

#[test]
fn embed_precision_f16_stays_within_1e_2_of_f32_and_of_pytorch() {
    if !gpu().supports_f16() {
        eprintln!("skipped: the adapter has no SHADER_F16");
        return;
    }
    let exp = TensorFile::open(format!("{DIR}/expected.safetensors")).unwrap();
    let (pixels, shape) = exp.f32("pixels").unwrap();
    let input = tmp("pixels_f16.safetensors");
    write_f32(&input, &[("pixel_values", &shape, &pixels)], &[]).unwrap();
    let ckpt = full_vocab_model();
    let texts = ["pick up the red cup", "open the drawer", "Put the spoon in the bowl."];
    let embed = |precision: &str| {
        let out = tmp(&format!("features_{precision}.safetensors"));
        let mut args = vec!["embed", "--checkpoint", ckpt.to_str().unwrap(), "--precision", precision];
        for t in &texts {
            args.extend(["--text", t]);
        }
        args.extend(["--pixels", input.to_str().unwrap(), "--out", out.to_str().unwrap()]);
        ok(&run(&args));
        (read(&out, "image").0, read(&out, "text").0)
    };
    let (image32, text32) = embed("f32");
    let (image16, text16) = embed("f16");
    rows_close("image", &image16, &image32, 32, 1e-2);
    rows_close("text", &text16, &text32, 32, 1e-2);
    // The fixture's vision tower is the PyTorch one (its token table was replaced above).
    rows_close("image against PyTorch", &image16, &exp.f32("image_eval").unwrap().0, 32, 1e-2);
}

#[test]
fn embed_errors_exit_1_with_a_clear_message() {
    let ckpt = format!("{DIR}/tiny.safetensors");
    let out = tmp("err_out.safetensors");
    let out = out.to_str().unwrap();
    fails_with(
        &run(&["embed", "--checkpoint", "/nonexistent/model.pth", "--text", "a", "--out", out]),
        &["/nonexistent/model.pth"],
    );
    fails_with(&run(&["embed", "--checkpoint", &ckpt, "--out", out]), &["nothing to embed"]);
    fails_with(
        &run(&["embed", "--checkpoint", &ckpt, "--image", "/nonexistent.png", "--out", out]),
        &["/nonexistent.png"],
    );
    // Real tokenizer ids do not fit the fixture's 256-token vocabulary.
    fails_with(
        &run(&["embed", "--checkpoint", &ckpt, "--text", "open the drawer", "--out", out]),
        &["vocabulary of 256"],
    );
    let bad = tmp("bad_pixels.safetensors");
    write_f32(&bad, &[("pixel_values", &[1, 3, 32, 32], &vec![0.0; 3 * 32 * 32])], &[]).unwrap();
    fails_with(
        &run(&["embed", "--checkpoint", &ckpt, "--pixels", bad.to_str().unwrap(), "--out", out]),
        &["[N, 3, 64, 64]", "[1, 3, 32, 32]"],
    );
    let unnamed = tmp("unnamed_pixels.safetensors");
    write_f32(&unnamed, &[("images", &[1, 3, 64, 64], &vec![0.0; 3 * 64 * 64])], &[]).unwrap();
    fails_with(
        &run(&["embed", "--checkpoint", &ckpt, "--pixels", unnamed.to_str().unwrap(), "--out", out]),
        &["pixel_values"],
    );
    // A truncated checkpoint, and a file that is not a CLIP state dict.
    let bytes = std::fs::read(&ckpt).unwrap();
    let cut = tmp("truncated.safetensors");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    fails_with(
        &run(&["embed", "--checkpoint", cut.to_str().unwrap(), "--text", "a", "--out", out]),
        &["truncated.safetensors"],
    );
    let other = tmp("other.safetensors");
    write_f32(&other, &[("weight", &[2, 2], &[1.0, 2.0, 3.0, 4.0])], &[]).unwrap();
    fails_with(
        &run(&["embed", "--checkpoint", other.to_str().unwrap(), "--text", "a", "--out", out]),
        &["other.safetensors", "visual"],
    );
}

#[test]
fn reward_prints_per_step_rewards_and_their_sum() {
    let ckpt = full_vocab_model();
    let dir = tmp("frames");
    std::fs::create_dir_all(&dir).unwrap();
    let mut frames = Vec::new();
    for t in 0..3u32 {
        let img = image::RgbImage::from_fn(40, 30, |x, y| {
            image::Rgb([(x * 6 + t * 40) as u8, (y * 8) as u8, (t * 90) as u8])
        });
        let p = dir.join(format!("frame_{t:03}.png"));
        img.save(&p).unwrap();
        frames.push(p);
    }
    let text = "open the drawer";
    let stdout = ok(&run(&[
        "reward",
        "--checkpoint",
        ckpt.to_str().unwrap(),
        "--text",
        text,
        "--frames",
        dir.to_str().unwrap(),
    ]));
    let rows: Vec<Vec<&str>> = stdout.lines().skip(1).map(|l| l.split('\t').collect()).collect();
    assert_eq!(rows.len(), 3, "{stdout}");
    let g = gpu();
    let model = ClipModel::load(&g, ckpt).unwrap();
    let _ng = no_grad();
    let feats: Vec<Vec<f32>> = frames
        .iter()
        .map(|p| {
            let px = Tensor::from_slice(&g, &preprocess_file(p, 64).unwrap(), &[1, 3, 64, 64]).unwrap();
            model.encode_image(&px).unwrap().to_vec().unwrap()
        })
        .collect();
    let ids = Tokenizer::new().unwrap().encode(text, false).unwrap();
    let want = cpu::zero_shot_rewards(&feats, &model.encode_text(&ids).unwrap().to_vec().unwrap());
    for (t, w) in want.iter().enumerate() {
        let got: f64 = rows[t][3].parse().unwrap();
        assert!((got - w).abs() < 1e-5, "step {t}: {got} vs {w}");
    }
    let total: f64 = rows[2][3].parse().unwrap();
    assert_eq!(rows[2][0], "total");
    assert!((total - want.iter().sum::<f64>()).abs() < 1e-5);
    // A pattern selects the same frames; one frame is not enough.
    let pattern = dir.join("frame_*.png");
    let again = ok(&run(&[
        "reward",
        "--checkpoint",
        ckpt.to_str().unwrap(),
        "--text",
        text,
        "--frames",
        pattern.to_str().unwrap(),
    ]));
    assert_eq!(again, stdout);
    let one = frames[0].to_str().unwrap();
    fails_with(
        &run(&["reward", "--checkpoint", ckpt.to_str().unwrap(), "--text", text, "--frames", one]),
        &["at least two frames"],
    );
}

#[test]
fn train_from_a_clip_checkpoint_then_embed_with_the_result() {
    let init = full_vocab_model();
    let dir = tmp("init_run");
    let _ = std::fs::remove_dir_all(&dir);
    let dir_s = dir.to_str().unwrap();
    let out = ok(&run(&[
        "train",
        "--init",
        init.to_str().unwrap(),
        "--steps",
        "2",
        "--batch-size",
        "4",
        "--micro-batch",
        "2",
        "--lr",
        "1e-3",
        "--warmup",
        "0",
        "--eval-videos",
        "0",
        "--out",
        dir_s,
    ]));
    let ckpt = dir.join("step-00000002.safetensors");
    assert!(out.contains(ckpt.to_str().unwrap()), "{out}");
    let metrics = std::fs::read_to_string(dir.join("metrics.jsonl")).unwrap();
    assert_eq!(metrics.lines().count(), 2, "{metrics}");
    for line in metrics.lines() {
        let v: serde_json::Value = serde_json::from_str(line).unwrap();
        assert!(v["loss"].as_f64().unwrap().is_finite(), "{line}");
    }

    // The result is a CLIP checkpoint of the same architecture with trained weights.
    let before = StateDict::load(init).unwrap();
    let after = StateDict::load(&ckpt).unwrap();
    let name = "visual.layer1.0.conv1.weight";
    let (a, b) = (before.get(name).unwrap(), after.get(name).unwrap());
    assert_eq!(a.shape, b.shape);
    assert!(a.data.iter().zip(&b.data).any(|(x, y)| x != y), "{name} did not change");

    let emb = tmp("init_run_embed.safetensors");
    let text = "lift the red ball";
    ok(&run(&[
        "embed",
        "--checkpoint",
        ckpt.to_str().unwrap(),
        "--text",
        text,
        "--out",
        emb.to_str().unwrap(),
    ]));
    let g = gpu();
    let model = ClipModel::load(&g, &ckpt).unwrap();
    let _ng = no_grad();
    let ids = Tokenizer::new().unwrap().encode_batch(&[text], false).unwrap();
    let (got, shape) = read(&emb, "text");
    assert_eq!(shape, [1, 32]);
    close("text", &got, &model.encode_text(&ids).unwrap().to_vec().unwrap(), 1e-5);
}
