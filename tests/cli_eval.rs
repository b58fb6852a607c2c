//! `decisionnce eval`, `train --eval-annotations/--eval-every` and `reward --plot` through the
//! binary, on a small synthetic dataset written by `synth`: eval's numbers recomputed from
//! `embed`'s features of the same frames and instructions, a trained checkpoint scoring above the
//! untrained one (and `eval` agreeing with `train`'s own held-out scores of both), every picture a
//! PNG of its stated size that is not blank, and clear errors on bad input.

use decisionnce::clip::{ClipConfig, ClipModel};
use decisionnce::io::TensorFile;
use decisionnce::plot::pictures::{
    EVAL_PNG, HEATMAP_PNG, HEATMAP_SIZE, HISTOGRAM_PNG, HISTOGRAM_SIZE, LOSS_PNG, REWARD_CURVES_PNG,
    REWARD_SIZE, TRAINING_SIZE, curves_size,
};
use decisionnce::{Gpu, data::frame_path};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::OnceLock;

fn run(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_decisionnce")).args(args).output().expect("binary runs")
}

fn ok(out: &Output) -> String {
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8_lossy(&out.stdout).into_owned()
}

fn fails_with(out: &Output, code: i32, needles: &[&str]) {
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(code), "{err}");
    for n in needles {
        assert!(err.contains(n), "'{n}' not in: {err}");
    }
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

fn base() -> PathBuf {
    std::path::Path::new(env!("CARGO_TARGET_TMPDIR"))
        .join(format!("decisionnce-cli-eval-{}", std::process::id()))
}

/// The dataset: 16 synthetic videos of 8 frames at 64 px (16 instructions in 8 mirrored pairs).
fn data() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = base().join("data");
        let _ = std::fs::remove_dir_all(&dir);
        ok(&run(&["synth", "--out", s(&dir), "--videos", "16", "--frames", "8", "--size", "64"]));
        dir
    })
}

fn annotations() -> PathBuf {
    data().join("annotations.csv")
}

fn mirrors() -> PathBuf {
    data().join("mirrors.csv")
}

/// `train` of the tiny model for 30 steps on the dataset into `out`, with `extra` flags; its
/// standard error.
fn train_tiny(out: &Path, extra: &[&str]) -> String {
    let csv = annotations();
    let mut args = vec!["train", "--data-root", s(data()), "--annotations", s(&csv), "--model", "tiny"];
    for (flag, value) in [
        ("--batch-size", "16"),
        ("--steps", "30"),
        ("--lr", "1e-3"),
        ("--warmup", "3"),
        ("--logit-scale", "20"),
        ("--crop-scale", "0.8"),
        ("--brightness", "0.1"),
        ("--threads", "1"),
        ("--save-every", "15"),
        // The tiny model's own 64 px, so that `untrained()` is the model train starts from (the
        // recipe gives it 96 px with data) and `embed`'s bicubic resize of the 32 px frames
        // stays as close to the loader's triangle filter as the recomputation below assumes.
        ("--resolution", "64"),
    ] {
        args.extend([flag, value]);
    }
    args.extend_from_slice(extra);
    args.extend(["--out", s(out)]);
    let output = run(&args);
    ok(&output);
    String::from_utf8_lossy(&output.stderr).into_owned()
}

/// A tiny model trained 30 steps on the dataset, scored on the same clips before, every 10 steps
/// and after (a test of training and of its evaluation, not of generalisation).
fn trained_run() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = base().join("run");
        let _ = std::fs::remove_dir_all(&dir);
        let (csv, m) = (annotations(), mirrors());
        let eval = ["--eval-annotations", s(&csv), "--eval-mirrors", s(&m), "--eval-every", "10"];
        let err = train_tiny(&dir, &eval);
        // The held-out clips are the training clips here, which train warns about.
        assert!(
            err.contains("warning: 16 of the 16 held-out clips share frames with training clips"),
            "{err}"
        );
        // From scratch with data, the recipe's loss is DecisionNCE-P.
        assert!(err.contains("training p on "), "{err}");
        dir
    })
}

fn trained() -> PathBuf {
    trained_run().join("step-00000030.safetensors")
}

/// The model `train` started from (`--model tiny`, seed 0), saved as a checkpoint.
fn untrained() -> &'static Path {
    static PATH: OnceLock<PathBuf> = OnceLock::new();
    PATH.get_or_init(|| {
        let g = Gpu::from_env().unwrap();
        let path = base().join("untrained.safetensors");
        std::fs::create_dir_all(base()).unwrap();
        ClipModel::init(&g, &ClipConfig::tiny(), 0)
            .unwrap()
            .state_dict()
            .unwrap()
            .save_safetensors(&path)
            .unwrap();
        path
    })
}

fn eval(checkpoint: &Path, out: &Path, extra: &[&str]) -> serde_json::Value {
    let (csv, m) = (annotations(), mirrors());
    let mut args = vec![
        "eval",
        "--checkpoint",
        s(checkpoint),
        "--data-root",
        s(data()),
        "--annotations",
        s(&csv),
        "--mirrors",
        s(&m),
        "--out",
        s(out),
    ];
    args.extend_from_slice(extra);
    let stdout = ok(&run(&args));
    assert!(stdout.contains("mean corr(t, c_t)") && stdout.contains("beats its mirror"), "{stdout}");
    serde_json::from_str(&std::fs::read_to_string(out.join("eval.json")).unwrap()).unwrap()
}

fn close(what: &str, got: f64, want: f64, tol: f64) {
    assert!((got - want).abs() <= tol, "{what}: eval gives {got}, the recomputation {want}");
}

/// A picture: a PNG of `size`, with more than a few colours and a real share of non-white pixels.
fn assert_picture(path: &Path, size: (u32, u32)) {
    let img = image::open(path).unwrap_or_else(|e| panic!("{}: {e}", path.display())).to_rgb8();
    assert_eq!(img.dimensions(), size, "{}", path.display());
    let mut colours = std::collections::HashSet::new();
    let mut inked = 0usize;
    for p in img.pixels() {
        colours.insert(p.0);
        inked += usize::from(p.0 != [255, 255, 255]);
    }
    let share = inked as f64 / (size.0 * size.1) as f64;
    assert!(
        colours.len() > 20 && share > 0.02,
        "{}: {} colours, {share:.3} non-white",
        path.display(),
        colours.len()
    );
}

fn pearson(y: &[f64]) -> f64 {
    let n = y.len() as f64;
    let (mt, my) = ((n - 1.0) / 2.0, y.iter().sum::<f64>() / n);
    let (mut a, mut b, mut c) = (0.0, 0.0, 0.0);
    for (t, v) in y.iter().enumerate() {
        a += (t as f64 - mt) * (v - my);
        b += (t as f64 - mt).powi(2);
        c += (v - my).powi(2);
    }
    if b == 0.0 || c == 0.0 { 0.0 } else { a / (b * c).sqrt() }
}

fn spearman(y: &[f64]) -> f64 {
    // Ranks with ties averaged, by counting: rank = 1 + below + (equal - 1) / 2.
    let ranks: Vec<f64> = y
        .iter()
        .map(|v| {
            let below = y.iter().filter(|w| *w < v).count() as f64;
            let equal = y.iter().filter(|w| *w == v).count() as f64;
            1.0 + below + (equal - 1.0) / 2.0
        })
        .collect();
    pearson(&ranks)
}

fn unit(v: &[f32]) -> Vec<f64> {
    let n = v.iter().map(|&x| x as f64 * x as f64).sum::<f64>().sqrt();
    v.iter().map(|&x| x as f64 / n).collect()
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// CSV rows as maps from the header's names (the fields here hold no commas or quotes).
fn csv_rows(path: &Path) -> Vec<HashMap<String, String>> {
    let text = std::fs::read_to_string(path).unwrap();
    let mut lines = text.lines();
    let head: Vec<&str> = lines.next().unwrap().split(',').collect();
    lines
        .map(|l| head.iter().map(|h| h.to_string()).zip(l.split(',').map(str::to_string)).collect())
        .collect()
}

#[test]
fn eval_aggregates_equal_a_recomputation_from_embed_features() {
    let out = base().join("eval-recompute");
    // 4 of each clip's 8 frames: offsets floor(7 k / 3) = 0, 2, 4, 7; batches of 5 frames cut clips.
    let json = eval(&trained(), &out, &["--frames-per-video", "4", "--batch-size", "5"]);
    let report = &json["report"];
    let rows = csv_rows(&out.join("per_clip.csv"));
    let notes = decisionnce::data::read_annotations(&annotations()).unwrap();
    assert_eq!(rows.len(), notes.len());
    let mut instructions: Vec<String> = Vec::new();
    for a in &notes {
        if !instructions.contains(&a.narration) {
            instructions.push(a.narration.clone());
        }
    }
    let twin: HashMap<String, String> = std::fs::read_to_string(mirrors())
        .unwrap()
        .lines()
        .flat_map(|l| {
            let (a, b) = l.split_once(',').unwrap();
            [(a.to_string(), b.to_string()), (b.to_string(), a.to_string())]
        })
        .collect();

    // The same frames and instructions through `embed`.
    let mut args = vec!["embed".to_string(), "--checkpoint".into(), s(&trained()).into()];
    for t in &instructions {
        args.extend(["--text".into(), t.clone()]);
    }
    for (a, row) in notes.iter().zip(&rows) {
        assert_eq!(row["narration_id"], a.narration_id);
        let frames: Vec<u32> = row["frames"].split(' ').map(|f| f.parse().unwrap()).collect();
        assert_eq!(frames, [0, 2, 4, 7].map(|o| a.start_frame + o), "{}", a.narration_id);
        for f in frames {
            args.extend(["--image".into(), s(&frame_path(data(), &a.video_id, f)).into()]);
        }
    }
    let feats = base().join("embed-features.safetensors");
    args.extend(["--out".into(), s(&feats).into()]);
    ok(&Command::new(env!("CARGO_BIN_EXE_decisionnce")).args(&args).output().unwrap());
    let file = TensorFile::open(&feats).unwrap();
    let ((image, ishape), (text, _)) = (file.f32("image").unwrap(), file.f32("text").unwrap());
    let d = ishape[1];
    let texts: Vec<Vec<f64>> = text.chunks(d).map(unit).collect();
    let images: Vec<Vec<f64>> = image.chunks(d).map(unit).collect();

    let totals_file = TensorFile::open(out.join("total_reward.safetensors")).unwrap();
    let (totals, tshape) = totals_file.f32("total_reward").unwrap();
    assert_eq!(tshape, vec![notes.len(), instructions.len()]);
    let k = instructions.len();
    let (mut sum_p, mut sum_s, mut positive, mut top1, mut top5, mut rank_sum) = (0.0, 0.0, 0, 0, 0, 0);
    let (mut mirror_clips, mut wins, mut sum_goal) = (0, 0, 0.0);
    let mut first_frames = Vec::new();
    for (i, (a, row)) in notes.iter().zip(&rows).enumerate() {
        let frames = &images[i * 4..(i + 1) * 4];
        let own = instructions.iter().position(|t| *t == a.narration).unwrap();
        let c = |j: usize| -> Vec<f64> { frames.iter().map(|f| dot(f, &texts[j])).collect() };
        let total = |j: usize| -> f64 {
            let c = c(j);
            c[3] - c[0]
        };
        let series = c(own);
        let (p, sp) = (pearson(&series), spearman(&series));
        sum_goal += pearson(&frames.iter().map(|f| dot(f, &frames[3])).collect::<Vec<f64>>());
        close("per-clip pearson", row["pearson"].parse().unwrap(), p, 2e-4);
        close("per-clip spearman", row["spearman"].parse().unwrap(), sp, 2e-4);
        close("per-clip total reward", row["total_reward"].parse().unwrap(), total(own), 2e-5);
        for j in 0..k {
            close("total_reward.safetensors", totals[i * k + j] as f64, total(j), 2e-5);
        }
        // The rank by total reward, ties against the own instruction; a near tie may go either way
        // between float32 on the device and float64 here, so only clear cases are compared.
        let gaps: Vec<f64> = (0..k).filter(|&j| j != own).map(|j| total(j) - total(own)).collect();
        let rank = 1 + gaps.iter().filter(|&&g| g >= 0.0).count();
        let got: usize = row["rank"].parse().unwrap();
        if gaps.iter().all(|g| g.abs() > 1e-5) {
            assert_eq!(got, rank, "{}", a.narration_id);
        }
        sum_p += p;
        sum_s += sp;
        positive += usize::from(p > 0.0);
        top1 += usize::from(got == 1);
        top5 += usize::from(got <= 5);
        rank_sum += got;
        if let Some(m) = twin.get(&a.narration) {
            let mj = instructions.iter().position(|t| t == m).unwrap();
            mirror_clips += 1;
            wins += usize::from(total(own) > total(mj));
            assert_eq!(row["mirror"], *m);
        }
        first_frames.push(frames[0].clone());
    }
    let n = notes.len() as f64;
    close("mean pearson", report["pearson"].as_f64().unwrap(), sum_p / n, 1e-4);
    close("mean spearman", report["spearman"].as_f64().unwrap(), sum_s / n, 1e-4);
    close("goal-image pearson", report["goal_pearson"].as_f64().unwrap(), sum_goal / n, 1e-4);
    close("positive share", report["positive_pearson"].as_f64().unwrap(), positive as f64 / n, 1e-12);
    close("top-1", report["top1"].as_f64().unwrap(), top1 as f64 / n, 1e-12);
    close("top-5", report["top5"].as_f64().unwrap(), top5 as f64 / n, 1e-12);
    close("mean rank", report["mean_rank"].as_f64().unwrap(), rank_sum as f64 / n, 1e-12);
    assert_eq!(report["mirror_clips"], mirror_clips);
    close(
        "mirror accuracy",
        report["mirror_accuracy"].as_f64().unwrap(),
        wins as f64 / mirror_clips as f64,
        1e-12,
    );
    // Table 2 over 16 clips: every draw takes them all, so the spread is 0.
    let mut pairs = (0.0, 0);
    for i in 0..first_frames.len() {
        for j in i + 1..first_frames.len() {
            pairs = (pairs.0 + dot(&first_frames[i], &first_frames[j]), pairs.1 + 1);
        }
    }
    let mut lbar = vec![0.0; d];
    for a in &notes {
        let t = &texts[instructions.iter().position(|x| *x == a.narration).unwrap()];
        lbar.iter_mut().zip(t).for_each(|(m, x)| *m += x);
    }
    let lbar = unit(&lbar.iter().map(|&x| x as f32).collect::<Vec<_>>());
    let to_l = first_frames.iter().map(|f| dot(f, &lbar)).sum::<f64>() / n;
    let ff = &report["first_frame"];
    assert_eq!((ff["sample"].as_u64(), ff["samplings"].as_u64()), (Some(16), Some(5)));
    close("first-frame similarity", ff["similarity"].as_f64().unwrap(), pairs.0 / pairs.1 as f64, 1e-4);
    close("similarity to the mean instruction", ff["to_language"].as_f64().unwrap(), to_l, 1e-4);
    close("first-frame spread", ff["similarity_std"].as_f64().unwrap(), 0.0, 1e-9);
    assert_eq!(json["checkpoint"], s(&trained()));
    assert_eq!(json["settings"]["frames_per_video"], 4);
}

#[test]
fn a_trained_checkpoint_scores_higher_and_eval_agrees_with_train() {
    let run_dir = trained_run();
    let before = eval(untrained(), &base().join("eval-untrained"), &[]);
    let after = eval(&trained(), &base().join("eval-trained"), &[]);
    let (b, a) = (&before["report"], &after["report"]);
    let num = |r: &serde_json::Value, k: &str| r[k].as_f64().unwrap();
    assert!(
        num(a, "pearson") > num(b, "pearson") + 0.1,
        "pearson {} -> {}",
        num(b, "pearson"),
        num(a, "pearson")
    );
    assert!(
        num(a, "mean_rank") < num(b, "mean_rank") - 1.0,
        "mean rank {} -> {}",
        num(b, "mean_rank"),
        num(a, "mean_rank")
    );
    assert!(num(a, "top5") > num(b, "top5"), "top-5 {} -> {}", num(b, "top5"), num(a, "top5"));
    // `train` scored the same clips the same way before (step 0), during and after training.
    let log: Vec<serde_json::Value> = std::fs::read_to_string(run_dir.join("eval.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let steps: Vec<u64> = log.iter().map(|l| l["step"].as_u64().unwrap()).collect();
    assert_eq!(steps, [0, 10, 20, 30]);
    for (from_train, from_eval) in [(&log[0]["report"], b), (&log[3]["report"], a)] {
        for key in ["pearson", "spearman", "top1", "top5", "mean_rank", "mirror_accuracy"] {
            close(key, num(from_train, key), num(from_eval, key), 1e-6);
        }
    }
    let final_json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run_dir.join("eval/eval.json")).unwrap()).unwrap();
    close("train's eval/eval.json", num(&final_json["report"], "pearson"), num(a, "pearson"), 1e-6);
    // Every picture of the evaluation.
    let out = base().join("eval-trained");
    assert_picture(&out.join(REWARD_CURVES_PNG), curves_size(6));
    assert_picture(&out.join(HEATMAP_PNG), HEATMAP_SIZE);
    assert_picture(&out.join(HISTOGRAM_PNG), HISTOGRAM_SIZE);
}

/// (step, loss) of a run's metrics.jsonl.
fn losses(dir: &Path) -> Vec<(u64, f64)> {
    std::fs::read_to_string(dir.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
        .map(|v| (v["step"].as_u64().unwrap(), v["loss"].as_f64().unwrap()))
        .collect()
}

#[test]
fn scoring_during_training_leaves_the_training_alone() {
    // The trained run's settings without any held-out scoring: the same losses, the same weights.
    let dir = base().join("run-without-eval");
    let _ = std::fs::remove_dir_all(&dir);
    let err = train_tiny(&dir, &[]);
    assert!(!err.contains("share frames"), "{err}");
    assert_eq!(losses(&dir), losses(trained_run()));
    // A weight, and BatchNorm's running statistics, which eval mode must not touch.
    for name in ["visual.conv1.weight", "visual.bn1.running_mean", "visual.layer4.0.bn3.running_var"] {
        let read = |p: &Path| TensorFile::open(p).unwrap().f32(name).unwrap().0;
        assert_eq!(read(&dir.join("step-00000030.safetensors")), read(&trained()), "{name}");
    }
    assert!(!dir.join("eval.jsonl").exists() && !dir.join("eval").exists(), "nothing scored");
}

#[test]
fn eval_scores_a_random_subset_with_videos() {
    let out = base().join("eval-subset");
    let json = eval(untrained(), &out, &["--videos", "5", "--seed", "3", "--frames-per-video", "3"]);
    assert_eq!(json["report"]["clips"], 5);
    assert_eq!(json["settings"]["videos"], 5);
    let rows = csv_rows(&out.join("per_clip.csv"));
    let ids: Vec<&str> = rows.iter().map(|r| r["narration_id"].as_str()).collect();
    let all: Vec<String> = decisionnce::data::read_annotations(&annotations())
        .unwrap()
        .into_iter()
        .map(|a| a.narration_id)
        .collect();
    // Five distinct clips of the dataset, in its order.
    let at: Vec<usize> = ids.iter().map(|id| all.iter().position(|a| a == id).unwrap()).collect();
    assert!(at.windows(2).all(|w| w[0] < w[1]), "{at:?}");
}

#[test]
fn train_draws_its_loss_and_held_out_scores() {
    let dir = trained_run();
    assert_picture(&dir.join(LOSS_PNG), TRAINING_SIZE);
    assert_picture(&dir.join(EVAL_PNG), TRAINING_SIZE);
    for name in [REWARD_CURVES_PNG, HEATMAP_PNG, HISTOGRAM_PNG] {
        assert!(dir.join("eval").join(name).is_file(), "{name}");
    }
}

#[test]
fn reward_plots_one_frame_sequence() {
    let plot = base().join("reward.png");
    let frames = data().join("SYN_00000").join("frame_*.jpg");
    let (ckpt, frames) = (trained(), frames.to_str().unwrap().to_string());
    let stdout = ok(&run(&[
        "reward",
        "--checkpoint",
        s(&ckpt),
        "--text",
        "turn on the blue lamp",
        "--frames",
        &frames,
        "--plot",
        s(&plot),
    ]));
    assert_eq!(stdout.lines().count(), 1 + 7 + 1, "{stdout}");
    assert_picture(&plot, REWARD_SIZE);
    // The picture may not replace a frame.
    let first = data().join("SYN_00000").join("frame_0000000001.jpg");
    let out =
        run(&["reward", "--checkpoint", s(&ckpt), "--text", "x", "--frames", &frames, "--plot", s(&first)]);
    fails_with(&out, 1, &["refusing to overwrite an input"]);
}

#[test]
fn eval_refuses_bad_input_before_any_work() {
    let (csv, m) = (annotations(), mirrors());
    let ck = untrained();
    let out = base().join("eval-refused");
    let with = |extra: &[&str]| {
        let mut args = vec!["eval", "--data-root", s(data()), "--out", s(&out)];
        args.extend_from_slice(extra);
        run(&args)
    };
    fails_with(
        &with(&["--checkpoint", "absent.safetensors", "--annotations", s(&csv)]),
        1,
        &["absent.safetensors"],
    );
    fails_with(&with(&["--checkpoint", s(ck), "--annotations", s(&csv), "--videos", "0"]), 2, &["--videos"]);
    fails_with(
        &with(&["--checkpoint", s(ck), "--annotations", s(&csv), "--frames-per-video", "1"]),
        2,
        &["--frames-per-video", "at least 2"],
    );
    let bad_csv = base().join("bad.csv");
    std::fs::write(&bad_csv, "narration_id,video_id\nx,y\n").unwrap();
    fails_with(&with(&["--checkpoint", s(ck), "--annotations", s(&bad_csv)]), 1, &["bad.csv"]);
    let other = base().join("other-mirrors.csv");
    std::fs::write(&other, "open the door,close the door\n").unwrap();
    fails_with(
        &with(&["--checkpoint", s(ck), "--annotations", s(&csv), "--mirrors", s(&other)]),
        1,
        &["other-mirrors.csv", "none of its 1 pairs"],
    );
    std::fs::write(&other, "a,b,c\n").unwrap();
    fails_with(
        &with(&["--checkpoint", s(ck), "--annotations", s(&csv), "--mirrors", s(&other)]),
        1,
        &["line 1"],
    );
    // Results that would replace an input.
    let inputs = base().join("inputs");
    std::fs::create_dir_all(&inputs).unwrap();
    let per_clip = inputs.join("per_clip.csv");
    std::fs::copy(&csv, &per_clip).unwrap();
    let out = run(&[
        "eval",
        "--checkpoint",
        s(ck),
        "--data-root",
        s(data()),
        "--annotations",
        s(&per_clip),
        "--mirrors",
        s(&m),
        "--out",
        s(&inputs),
    ]);
    fails_with(&out, 1, &["refusing to overwrite an input"]);
    assert!(!base().join("eval-refused").exists(), "nothing was written");
    // train's held-out flags, refused before the run's folder is made.
    let run_dir = base().join("train-refused");
    let train = |extra: &[&str]| {
        let mut args = vec!["train", "--out", s(&run_dir), "--batch-size", "4", "--steps", "2"];
        args.extend_from_slice(extra);
        run(&args)
    };
    fails_with(
        &train(&["--data-root", s(data()), "--annotations", s(&csv), "--eval-videos", "5"]),
        1,
        &["--eval-annotations"],
    );
    fails_with(
        &train(&["--data-root", s(data()), "--annotations", s(&csv), "--eval-every", "1"]),
        1,
        &["--eval-every"],
    );
    fails_with(&train(&["--eval-videos", "0", "--eval-every", "1"]), 1, &["--eval-every"]);
    fails_with(&train(&["--eval-every", "0"]), 2, &["--eval-every"]);
    assert!(!run_dir.exists(), "the run's folder was made");
}
