//! `decisionnce train` through the binary: settings checked before any work, checkpoints that are
//! only ever good, honest resumes, one run per folder, Ctrl-C, over-long instructions, and runs
//! killed at random points that resume to the uninterrupted run's losses.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

/// The smallest runs: the tiny model on the synthetic videos, four segments a step, no evaluation.
const TINY: &[&str] =
    &["--batch-size", "4", "--micro-batch", "4", "--eval-videos", "0", "--threads", "1", "--warmup", "1"];

/// `train --out OUT` with `args`, and the tiny settings `args` does not give itself.
fn command(out: &Path, args: &[&str]) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_decisionnce"));
    c.arg("train").arg("--out").arg(out);
    for pair in TINY.chunks(2) {
        let given = args.iter().any(|a| a.split('=').next() == Some(pair[0]));
        if !given {
            c.args(pair);
        }
    }
    c.args(args);
    c
}

fn train(out: &Path, args: &[&str]) -> Output {
    command(out, args).output().expect("binary runs")
}

fn spawn(out: &Path, args: &[&str]) -> Child {
    command(out, args).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().expect("binary starts")
}

fn text(bytes: &[u8]) -> String {
    String::from_utf8_lossy(bytes).into_owned()
}

fn folder(name: &str) -> PathBuf {
    let dir = std::path::Path::new(env!("CARGO_TARGET_TMPDIR"))
        .join(format!("decisionnce-cli-train-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

/// Writes the synthetic dataset of `videos` videos of `frames` 32 px frames into `data`.
fn synthesize(data: &Path, videos: &str, frames: &str) {
    let synth = Command::new(env!("CARGO_BIN_EXE_decisionnce"))
        .args(["synth", "--videos", videos, "--frames", frames, "--size", "32", "--out"])
        .arg(data)
        .output()
        .unwrap();
    assert!(synth.status.success(), "{}", text(&synth.stderr));
}

/// (step, loss) of every line of `out/metrics.jsonl`, skipping a line cut short by a kill.
fn metrics(out: &Path) -> Vec<(u64, f64)> {
    let Ok(text) = std::fs::read_to_string(out.join("metrics.jsonl")) else { return Vec::new() };
    text.lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .map(|v| (v["step"].as_u64().unwrap(), v["loss"].as_f64().unwrap()))
        .collect()
}

/// Waits until `out/metrics.jsonl` shows step `step` (or the child ends).
fn wait_for_step(child: &mut Child, out: &Path, step: u64) {
    let began = Instant::now();
    while !metrics(out).iter().any(|&(s, _)| s >= step) {
        if let Some(status) = child.try_wait().unwrap() {
            panic!("train ended ({status}) before step {step}");
        }
        assert!(began.elapsed() < Duration::from_secs(300), "no step {step} after 5 minutes");
        std::thread::sleep(Duration::from_millis(10));
    }
}

fn files(dir: &Path) -> Vec<String> {
    let mut names: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    names
}

#[test]
fn settings_out_of_range_are_refused_before_any_work() {
    let dir = folder("ranges");
    for (setting, flag) in [
        ("--frames=0", "--frames"),
        // With an automatic micro-batch, whose size is worked out per frame.
        ("--frames=0 --micro-batch=auto", "--frames"),
        ("--lr=nan", "--lr"),
        ("--lr=inf", "--lr"),
        ("--lr=-1", "--lr"),
        ("--lr=0", "--lr"),
        ("--text-lr=0", "--text-lr"),
        ("--text-lr=nan", "--text-lr"),
        ("--weight-decay=-1", "--weight-decay"),
        ("--weight-decay=nan", "--weight-decay"),
        ("--clip-grad=-1", "--clip-grad"),
        ("--clip-grad=0", "--clip-grad"),
        ("--brightness=1.5", "--brightness"),
        ("--brightness=-0.5", "--brightness"),
        ("--crop-scale=0", "--crop-scale"),
        ("--crop-scale=1.5", "--crop-scale"),
        ("--crop-scale=nan", "--crop-scale"),
        ("--batch-size=0", "--batch-size"),
        ("--micro-batch=0", "--micro-batch"),
        ("--micro-batch=5", "--micro-batch"),
        ("--steps=0", "--steps"),
        ("--save-every=0", "--save-every"),
        ("--warmup=3", "--warmup"),
        ("--threads=0", "--threads"),
        ("--logit-scale=-1", "--logit-scale"),
        ("--logit-scale=inf", "--logit-scale"),
        ("--loss-scale=0", "--loss-scale"),
        ("--loss-scale=-1", "--loss-scale"),
        ("--loss-scale=nan", "--loss-scale"),
        ("--loss-scale=inf", "--loss-scale"),
        ("--synthetic-videos=0", "--synthetic-videos"),
        // The user's data has its own size.
        ("--synthetic-videos=480 --data-root=frames --annotations=clips.csv", "--synthetic-videos"),
    ] {
        let mut args: Vec<&str> = setting.split(' ').collect();
        if !setting.starts_with("--steps") {
            args.push("--steps=2");
        }
        let out = train(&dir, &args);
        let err = text(&out.stderr);
        assert_eq!(out.status.code(), Some(1), "{setting}: {err}");
        assert!(err.starts_with("error: ") && err.contains(flag), "{setting}: {err}");
        assert!(!dir.exists(), "{setting}: the folder was touched");
    }
}

#[test]
fn parameters_that_overflow_are_never_checkpointed() {
    let dir = folder("overflow");
    // lr 1e38 over Adam's first bias correction (0.1) is infinite: every updated weight overflows
    // in the first step, while that step's loss (computed before the update) is still finite.
    let out = train(&dir, &["--lr", "1e38", "--warmup", "0", "--steps", "2", "--save-every", "1"]);
    let err = text(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(err.contains("after step 1") && err.contains("NaN or infinite values"), "{err}");
    assert!(err.contains("The last good checkpoint is none"), "{err}");
    assert_eq!(files(&dir), vec!["metrics.jsonl".to_string()], "no checkpoint, no temporary, no lock");
    std::fs::remove_dir_all(&dir).unwrap();

    // lr 1e37 keeps the first update finite (weights near 1e38), so step 1 is saved; step 2's loss
    // is not, and the error names the spoiled tensors and step 1 as the good checkpoint.
    let out = train(&dir, &["--lr", "1e37", "--warmup", "0", "--steps", "3", "--save-every", "1"]);
    let err = text(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(err.contains("the loss became NaN at step 2") && err.contains("NaN or infinite values"), "{err}");
    let good = dir.join("step-00000001.safetensors");
    assert!(
        err.contains(&format!("The last good checkpoint (all its tensors finite) is {}", good.display())),
        "{err}"
    );
    let (tensors, _) = decisionnce::train::checkpoint::load(&good).unwrap();
    assert!(decisionnce::train::checkpoint::non_finite(&tensors).is_empty());
    assert!(!dir.join("step-00000002.safetensors").exists());
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn resume_refuses_changed_settings_and_unreadable_checkpoints() {
    let dir = folder("resume");
    let out = train(&dir, &["--steps", "2", "--save-every", "2"]);
    assert!(out.status.success(), "{}", text(&out.stderr));

    let out = train(
        &dir,
        &[
            "--resume",
            "--steps",
            "4",
            "--lr",
            "2e-3",
            "--seed",
            "1",
            "--loss",
            "decisionnce-t",
            "--model",
            "rn50",
        ],
    );
    let err = text(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    for needle in [
        "--lr: 0.001 in the checkpoint, 0.002 now",
        "--seed: 0 in the checkpoint, 1 now",
        "--loss: p in the checkpoint, t now",
        "--model/--init: custom",
        "--resume-override",
    ] {
        assert!(err.contains(needle), "{needle}: {err}");
    }

    let out = train(&dir, &["--resume", "--steps", "1"]);
    let err = text(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(err.contains("--steps 1 is below the step 2"), "{err}");

    let out = train(&dir, &["--resume", "--steps", "3", "--lr", "2e-3", "--resume-override"]);
    let err = text(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(err.contains("note: --resume-override: --lr: 0.001 in the checkpoint, 0.002 now"), "{err}");
    assert!(err.contains("resuming from step 2 (checkpoint ") && err.contains("step-00000002"), "{err}");
    let steps: Vec<u64> = metrics(&dir).iter().map(|m| m.0).collect();
    assert_eq!(steps, vec![1, 2, 3]);

    // A newest checkpoint cut short names the one to use instead.
    let newest = dir.join("step-00000003.safetensors");
    let bytes = std::fs::read(&newest).unwrap();
    std::fs::write(&newest, &bytes[..bytes.len() / 2]).unwrap();
    let out = train(&dir, &["--resume", "--steps", "4", "--lr", "2e-3"]);
    let err = text(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(err.contains("step-00000003") && err.contains("truncated"), "{err}");
    assert!(
        err.contains("move or delete") && err.contains("continue from") && err.contains("step-00000002"),
        "{err}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn one_run_per_folder_and_ctrl_c_exits_130_after_its_checkpoint() {
    let dir = folder("lock");
    let mut first = spawn(&dir, &["--steps", "1000", "--save-every", "1000"]);
    wait_for_step(&mut first, &dir, 1);
    // A second run on the folder is refused while the first lives, naming the folder and holder.
    let second = train(&dir, &["--resume", "--steps", "2"]);
    let err = text(&second.stderr);
    assert_eq!(second.status.code(), Some(1), "{err}");
    assert!(err.contains(&dir.display().to_string()), "{err}");
    assert!(err.contains(&format!("process {}", first.id())), "{err}");

    let kill = Command::new("kill").args(["-INT", &first.id().to_string()]).status().unwrap();
    assert!(kill.success());
    let out = first.wait_with_output().unwrap();
    let (stdout, stderr) = (text(&out.stdout), text(&out.stderr));
    assert_eq!(out.status.code(), Some(130), "{stdout}{stderr}");
    assert!(stdout.contains("by Ctrl-C; continue with --resume"), "{stdout}");
    assert!(stderr.contains("interrupted: finishing the current step"), "{stderr}");
    // Not a terminal: whole lines, no carriage returns.
    assert!(!stderr.contains('\r'), "{stderr:?}");
    let done = metrics(&dir).last().unwrap().0;
    let names = files(&dir);
    assert!(names.contains(&format!("step-{done:08}.safetensors")), "{names:?}");
    assert!(!names.iter().any(|n| n.contains("lock") || n.ends_with(".tmp")), "{names:?}");
    std::fs::remove_dir_all(&dir).unwrap();

    // The metrics of a start that failed before its first checkpoint are a run too.
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(dir.join("metrics.jsonl"), "").unwrap();
    let out = train(&dir, &["--steps", "1"]);
    let err = text(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(err.contains("metrics.jsonl") && err.contains("--resume"), "{err}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn instructions_longer_than_the_context_need_truncate() {
    let dir = folder("long");
    let data = dir.join("data");
    synthesize(&data, "6", "4");
    let csv = data.join("annotations.csv");
    let long = vec!["open"; 90].join(" ");
    let rows = std::fs::read_to_string(&csv).unwrap().replacen("turn on the blue lamp", &long, 1);
    std::fs::write(&csv, rows).unwrap();
    let out_dir = dir.join("run");
    let data_args =
        ["--data-root", data.to_str().unwrap(), "--annotations", csv.to_str().unwrap(), "--model", "tiny"];
    let out = train(&out_dir, &[&data_args[..], &["--steps", "1"]].concat());
    let err = text(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(err.contains("1 of 6 instructions are longer than the text context of 77 tokens"), "{err}");
    assert!(err.contains("is 92") && err.contains("--truncate"), "{err}");
    assert!(!out_dir.join("metrics.jsonl").exists(), "refused before training");
    let out = train(&out_dir, &[&data_args[..], &["--steps", "1", "--truncate"]].concat());
    let err = text(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(err.contains("note: --truncate: 1 of 6 instructions"), "{err}");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// From scratch with data the tiny model trains at 96 px (the recipe's), `--resolution` sets
/// another, a bad one is refused before any work, the checkpoint records it (its attention pool's
/// 3x3 grid, so `embed` reads it at 96), and a resume at another resolution is refused.
#[test]
fn the_tiny_model_from_scratch_with_data_trains_at_96_px_unless_told() {
    let dir = folder("resolution");
    let data = dir.join("data");
    synthesize(&data, "6", "4");
    let csv = data.join("annotations.csv");
    let data_args =
        ["--data-root", data.to_str().unwrap(), "--annotations", csv.to_str().unwrap(), "--model", "tiny"];
    let run96 = dir.join("run96");
    let out = train(&run96, &[&data_args[..], &["--steps", "1"]].concat());
    let err = text(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(err.contains("recipe scratch") && err.contains(": 96 px input, lr"), "{err}");
    let ckpt = run96.join("step-00000001.safetensors");
    let (tensors, state) = decisionnce::train::checkpoint::load(&ckpt).unwrap();
    assert_eq!(state["resolution"].as_u64(), Some(96), "{state}");
    let pos = tensors.iter().find(|(n, _)| n == "visual.attnpool.positional_embedding").unwrap();
    assert_eq!(pos.1.shape[0], 3 * 3 + 1, "a 3x3 grid and the mean token");
    let frame = std::fs::read_dir(data.join("SYN_00000")).unwrap().next().unwrap().unwrap().path();
    let embedded = dir.join("e.safetensors");
    let embed = Command::new(env!("CARGO_BIN_EXE_decisionnce"))
        .args(["embed", "--checkpoint", ckpt.to_str().unwrap(), "--image", frame.to_str().unwrap(), "--out"])
        .arg(&embedded)
        .output()
        .unwrap();
    assert!(embed.status.success(), "{}", text(&embed.stderr));
    // The resolution asked for, on a resume too.
    let run64 = dir.join("run64");
    let out = train(&run64, &[&data_args[..], &["--steps", "1", "--resolution", "64"]].concat());
    assert!(out.status.success() && text(&out.stderr).contains(": 64 px input, lr"), "{}", text(&out.stderr));
    let resumed = train(&run64, &[&data_args[..], &["--steps", "2", "--resume"]].concat());
    let err = text(&resumed.stderr);
    assert_eq!(resumed.status.code(), Some(1), "{err}");
    assert!(err.contains("at 64 px") && err.contains("at 96 px"), "the architectures named: {err}");
    let resumed =
        train(&run64, &[&data_args[..], &["--steps", "2", "--resume", "--resolution", "64"]].concat());
    assert!(resumed.status.success(), "{}", text(&resumed.stderr));
    // A deeper text tower: in the checkpoint's tensors and architecture, kept on a resume.
    let deep = dir.join("deep");
    let out = train(&deep, &[&data_args[..], &["--steps", "1", "--text-layers", "3"]].concat());
    assert!(out.status.success(), "{}", text(&out.stderr));
    let (tensors, _) = decisionnce::train::checkpoint::load(&deep.join("step-00000001.safetensors")).unwrap();
    let has_block =
        |i: usize| tensors.iter().any(|(n, _)| n.starts_with(&format!("transformer.resblocks.{i}.")));
    assert!(has_block(2) && !has_block(3), "three text blocks");
    let resumed = train(&deep, &[&data_args[..], &["--steps", "2", "--resume"]].concat());
    let err = text(&resumed.stderr);
    assert_eq!(resumed.status.code(), Some(1), "{err}");
    assert!(err.contains("text 3 layers") && err.contains("text 2 layers"), "the architectures named: {err}");
    for bad in ["48", "0"] {
        let refused = dir.join(format!("bad{bad}"));
        let out = train(&refused, &[&data_args[..], &["--steps", "1", "--resolution", bad]].concat());
        let err = text(&out.stderr);
        assert_eq!(out.status.code(), Some(1), "{err}");
        assert!(err.contains("--resolution must be a multiple of 32"), "{err}");
        assert!(!refused.join("metrics.jsonl").exists(), "refused before training");
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Kills a run with SIGKILL at three seeded points, resumes it each time, and checks that every
/// step is logged once with exactly the losses of a run that was never interrupted.
#[test]
fn runs_killed_at_random_points_resume_to_the_same_losses() {
    const STEPS: u64 = 10;
    let settings = ["--steps", "10", "--save-every", "2", "--seed", "3", "--resume"];
    let whole = folder("kill-whole");
    let out = train(&whole, &settings);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let reference = metrics(&whole);
    assert_eq!(reference.iter().map(|m| m.0).collect::<Vec<_>>(), (1..=STEPS).collect::<Vec<_>>());

    // Seeded kill points, each at least two steps after the last (so lines of the killed process
    // are never mistaken for the new one's): within 1..=3, then +2..=3 twice.
    let mut state = 0x2545_f491_4f6c_dd1du64;
    let mut next = |n: u64| {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        state % n
    };
    let first = 1 + next(3);
    let second = first + 2 + next(2);
    let third = second + 2 + next(2);
    let killed = folder("kill-split");
    for point in [first, second, third] {
        let mut child = spawn(&killed, &settings);
        wait_for_step(&mut child, &killed, point);
        child.kill().unwrap();
        child.wait().unwrap();
    }
    let out = train(&killed, &settings);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let resumed = metrics(&killed);
    assert_eq!(resumed.iter().map(|m| m.0).collect::<Vec<_>>(), (1..=STEPS).collect::<Vec<_>>());
    assert_eq!(resumed, reference, "kills at steps {first}, {second}, {third}");
    // The default recipe learns its logit scale: it too continues exactly.
    assert_eq!(logit_scales(&killed), logit_scales(&whole));
    assert!(
        !files(&killed).iter().any(|n| n.ends_with(".tmp") || n.contains("lock")),
        "{:?}",
        files(&killed)
    );
    std::fs::remove_dir_all(&whole).unwrap();
    std::fs::remove_dir_all(&killed).unwrap();
}

/// The learned logit scale of each line of `out/metrics.jsonl`.
fn logit_scales(out: &Path) -> Vec<f64> {
    let text = std::fs::read_to_string(out.join("metrics.jsonl")).unwrap();
    text.lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap()["logit_scale"].as_f64().unwrap())
        .collect()
}

#[test]
fn the_recipe_follows_the_start_and_the_learned_scale_trains_and_resumes() {
    use decisionnce::train::checkpoint;
    let initial = (1.0f64 / 0.07).ln();
    let out = train(&folder("recipe-flag"), &["--logit-scale", "fast"]);
    let err = text(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(err.contains("--logit-scale") && err.contains("'learn'"), "{err}");
    // From scratch: the scratch recipe, whose logit scale is learned from CLIP's ln(1 / 0.07).
    let whole = folder("recipe-whole");
    let out = train(&whole, &["--steps", "3", "--model", "tiny"]);
    let err = text(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(
        err.contains("recipe scratch (from random weights)") && err.contains("logit scale learn"),
        "{err}"
    );
    assert!(text(&out.stdout).contains("learned logit scale: "), "{}", text(&out.stdout));
    // On the synthetic videos the recipe adds the CLIP loss and the hard negatives; the CLIP-loss
    // baseline, which is that loss already, trains without the extra term.
    assert!(
        err.contains("auxiliary CLIP loss x1")
            && err.contains("batches packed with instructions one word apart"),
        "{err}"
    );
    let baseline = folder("recipe-clip");
    let out = train(&baseline, &["--steps", "1", "--loss", "clip"]);
    let clip_err = text(&out.stderr);
    assert!(out.status.success() && !clip_err.contains("auxiliary CLIP loss"), "{clip_err}");
    std::fs::remove_dir_all(&baseline).unwrap();
    let scales = logit_scales(&whole);
    assert_eq!(scales.len(), 3);
    assert!(scales.windows(2).all(|w| w[0] != w[1]), "the scale moves every step: {scales:?}");
    assert!(
        scales.iter().all(|&s| (s.ln() - initial).abs() < 0.05),
        "small steps from ln(1/0.07): {scales:?}"
    );
    let (tensors, state) = checkpoint::load(&whole.join("step-00000003.safetensors")).unwrap();
    assert_eq!((state["recipe"].as_str(), state["logit_scale"].as_str()), (Some("scratch"), Some("learn")));
    let find = |name: &str| tensors.iter().find(|(n, _)| n == name).map(|(_, t)| t.data.clone());
    let saved = find("logit_scale").expect("the checkpoint holds the learned logit_scale");
    assert!((saved[0].exp() as f64 - scales[2]).abs() < 1e-3 * scales[2], "{saved:?} {scales:?}");
    assert!(find("optimizer.exp_avg.logit_scale").is_some_and(|m| m[0] != 0.0));

    // Resumed, the scale continues from its checkpoint with its Adam moments (as
    // runs_killed_at_random_points_resume_to_the_same_losses checks); a fixed scale now is a
    // changed setting.
    let out = train(&whole, &["--steps", "4", "--resume", "--logit-scale", "20"]);
    let err = text(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(err.contains("--logit-scale: learn in the checkpoint, 20 now"), "{err}");

    // From a CLIP-format checkpoint: the official recipe (fixed scale 100, lr 1e-5), and the
    // checkpoint's own logit_scale is kept as it was, untrained.
    let tuned = folder("recipe-init");
    let init = whole.join("step-00000003.safetensors");
    let out = train(&tuned, &["--steps", "1", "--init", init.to_str().unwrap()]);
    let err = text(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(
        err.contains("recipe official") && err.contains("logit scale 100") && err.contains("lr 1.0e-5"),
        "{err}"
    );
    let (tensors, state) = checkpoint::load(&tuned.join("step-00000001.safetensors")).unwrap();
    assert_eq!((state["recipe"].as_str(), state["logit_scale"].as_f64()), (Some("official"), Some(100.0)));
    let kept = tensors.iter().find(|(n, _)| n == "logit_scale").map(|(_, t)| t.data.clone());
    assert_eq!(kept, Some(saved));
    // Resumed with neither --init nor --model, the run keeps the recipe its checkpoint records.
    let out = train(&tuned, &["--steps", "2", "--resume"]);
    let err = text(&out.stderr);
    assert!(out.status.success() && err.contains("recipe official"), "{err}");
    for dir in [whole, tuned] {
        std::fs::remove_dir_all(&dir).unwrap();
    }
}

/// `--loss-scale`: a word that is not a setting is refused naming the choices; a dynamic run
/// says so in its banner, logs the scale and the skipped steps with every step, records the
/// scaler in its checkpoints and says at the end how many steps it skipped; resumed, the setting
/// must match. A scale that overflows every gradient skips every step.
#[test]
fn the_loss_scale_is_logged_checkpointed_and_kept_on_resume() {
    use decisionnce::train::checkpoint;
    let dir = folder("loss-scale");
    let out = train(&dir, &["--loss-scale", "fast", "--steps", "2"]);
    let err = text(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(err.contains("--loss-scale") && err.contains("'dynamic', 'none' or a number"), "{err}");
    assert!(!dir.exists());
    let out = train(&dir, &["--loss-scale", "dynamic", "--steps", "2", "--save-every", "1"]);
    let err = text(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(err.contains(", loss scale dynamic"), "{err}");
    let stdout = text(&out.stdout);
    assert!(stdout.contains("loss scale: 65536 at the end, 0 of 2 steps skipped"), "{stdout}");
    let lines = decisionnce::train::run::read_step_lines(&dir.join("metrics.jsonl")).unwrap();
    assert_eq!(lines.len(), 2);
    for l in &lines {
        assert_eq!((l["loss_scale"].as_f64(), l["skipped_steps"].as_u64()), (Some(65536.0), Some(0)), "{l}");
    }
    let state = checkpoint::read_state(&dir.join("step-00000002.safetensors")).unwrap();
    assert_eq!(state["loss_scale"], "dynamic");
    assert_eq!(
        state["loss_scaler"],
        serde_json::json!({"scale": 65536.0, "good_steps": 2, "skipped_steps": 0})
    );
    // Resumed without the flag is resumed unscaled: a changed setting.
    let out = train(&dir, &["--steps", "3", "--resume"]);
    let err = text(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(err.contains("--loss-scale: dynamic in the checkpoint, none now"), "{err}");
    let out = train(&dir, &["--steps", "3", "--resume", "--loss-scale", "dynamic"]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    assert!(text(&out.stdout).contains("0 of 3 steps skipped"), "{}", text(&out.stdout));
    let state = checkpoint::read_state(&dir.join("step-00000003.safetensors")).unwrap();
    assert_eq!(state["loss_scaler"]["good_steps"], 3, "{state}");
    std::fs::remove_dir_all(&dir).unwrap();

    // A fixed scale of 1e38 overflows every gradient: every step is skipped, Adam never moves
    // (its moments stay zero), and the run says so.
    let out = train(&dir, &["--loss-scale", "1e38", "--steps", "2"]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    assert!(text(&out.stdout).contains("2 of 2 steps skipped"), "{}", text(&out.stdout));
    let (tensors, state) = checkpoint::load(&dir.join("step-00000002.safetensors")).unwrap();
    assert_eq!(state["loss_scaler"]["skipped_steps"], 2, "{state}");
    let moments: Vec<_> = tensors.iter().filter(|(n, _)| n.starts_with("optimizer.")).collect();
    assert!(!moments.is_empty());
    assert!(moments.iter().all(|(_, t)| t.data.iter().all(|&x| x == 0.0)), "Adam's moments moved");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// `--precision f16`: mixed precision with dynamic loss scaling unless told otherwise, said in
/// the banner and recorded in the checkpoints (whose tensors stay f32); resumed, the precision
/// must match. A precision that is not one is refused naming the choices.
#[test]
fn precision_f16_trains_with_dynamic_scaling_and_is_kept_on_resume() {
    use decisionnce::train::checkpoint;
    let dir = folder("precision");
    let out = train(&dir, &["--precision", "bf16", "--steps", "2"]);
    let err = text(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(err.contains("expected f32 or f16"), "{err}");
    let gpu = decisionnce::Gpu::from_env().unwrap();
    if !gpu.supports_f16() {
        let out = train(&dir, &["--precision", "f16", "--steps", "2"]);
        assert_eq!(out.status.code(), Some(1));
        assert!(text(&out.stderr).contains("SHADER_F16"), "{}", text(&out.stderr));
        return;
    }
    let out = train(&dir, &["--precision", "f16", "--steps", "2"]);
    let err = text(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(err.contains(", loss scale dynamic, f16 activations"), "{err}");
    let (tensors, state) = checkpoint::load(&dir.join("step-00000002.safetensors")).unwrap();
    assert_eq!((state["precision"].as_str(), state["loss_scale"].as_str()), (Some("f16"), Some("dynamic")));
    assert!(tensors.iter().all(|(_, t)| t.dtype != decisionnce::io::DType::F16), "an f16 tensor was saved");
    let out = train(&dir, &["--steps", "3", "--resume", "--loss-scale", "dynamic"]);
    let err = text(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(err.contains("--precision: f16 in the checkpoint, f32 now"), "{err}");
    let out = train(&dir, &["--steps", "3", "--resume", "--precision", "f16"]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    std::fs::remove_dir_all(&dir).unwrap();
}

/// `--loss vip|liv|r3m` trains end to end on the synthetic videos, and their checkpoints load in
/// eval; R3M's (with its reward head) also in embed and reward, and its resumed run repeats the
/// uninterrupted one's losses (one baseline for the resume, to keep the test short).
#[test]
fn baselines_train_resume_and_their_checkpoints_load_everywhere() {
    let data = folder("baselines-data");
    synthesize(&data, "4", "6");
    let run = |args: &[&str]| Command::new(env!("CARGO_BIN_EXE_decisionnce")).args(args).output().unwrap();
    let annotations = data.join("annotations.csv");
    for loss in ["vip", "liv", "r3m"] {
        let whole = folder(&format!("{loss}-whole"));
        let steps = if loss == "r3m" { "4" } else { "2" };
        let args = ["--loss", loss, "--steps", steps, "--save-every", "2", "--r3m-hidden", "16"];
        let r = train(&whole, &args);
        assert!(r.status.success(), "{loss}: {}", text(&r.stderr));
        let ckpt = whole.join(format!("step-0000000{steps}.safetensors"));
        let ckpt = ckpt.to_str().unwrap();
        let eval_out = whole.join("eval-cli");
        let eval = run(&[
            "eval",
            "--checkpoint",
            ckpt,
            "--data-root",
            data.to_str().unwrap(),
            "--annotations",
            annotations.to_str().unwrap(),
            "--frames-per-video",
            "4",
            "--out",
            eval_out.to_str().unwrap(),
        ]);
        assert!(eval.status.success(), "{loss} eval: {}", text(&eval.stderr));
        if loss == "r3m" {
            let split = folder("r3m-split");
            let mut first = args.to_vec();
            first[3] = "2";
            assert!(train(&split, &first).status.success());
            let mut resume = args.to_vec();
            resume.push("--resume");
            let r = train(&split, &resume);
            assert!(r.status.success(), "{loss} resume: {}", text(&r.stderr));
            assert_eq!(metrics(&whole), metrics(&split), "{loss}: the resumed run's losses");
            assert_eq!(metrics(&whole).len(), 4);
            // Another setting of the baseline is a changed setting.
            let mut changed = resume.clone();
            changed[3] = "8";
            changed.extend(["--baseline-negatives", "2"]);
            let err = text(&train(&split, &changed).stderr);
            assert!(err.contains("--baseline-negatives: 3 in the checkpoint, 2 now"), "{loss}: {err}");
            let frames = data.join("SYN_00000");
            let embedded = whole.join("e.safetensors");
            for (what, out) in [
                (
                    "embed",
                    run(&[
                        "embed",
                        "--checkpoint",
                        ckpt,
                        "--text",
                        "open the drawer",
                        "--out",
                        embedded.to_str().unwrap(),
                    ]),
                ),
                (
                    "reward",
                    run(&[
                        "reward",
                        "--checkpoint",
                        ckpt,
                        "--text",
                        "open the drawer",
                        "--frames",
                        frames.to_str().unwrap(),
                    ]),
                ),
            ] {
                assert!(out.status.success(), "{loss} {what}: {}", text(&out.stderr));
            }
            let _ = std::fs::remove_dir_all(&split);
        }
        let _ = std::fs::remove_dir_all(&whole);
    }
    // A baseline draws its own frames.
    let out = folder("baseline-frames");
    let err = text(&train(&out, &["--loss", "vip", "--frames", "3"]).stderr);
    assert!(err.contains("leave --frames and --sampling out"), "{err}");
    let _ = std::fs::remove_dir_all(&data);
}

/// The synthetic held-out videos repeat the training videos' names but not their frames (their
/// own seed), so the default run scores them without the shared-frames warning; frames/s stays
/// a plausible rate up to the last step (an average over the run, not one step's interval).
#[test]
fn the_synthetic_run_scores_its_held_out_videos_without_a_shared_frames_warning() {
    let out = folder("held-out");
    let run = train(&out, &["--steps", "3", "--eval-videos", "2"]);
    let err = text(&run.stderr);
    assert!(run.status.success(), "{err}");
    assert!(!err.contains("share frames"), "{err}");
    let text = std::fs::read_to_string(out.join("metrics.jsonl")).unwrap();
    for line in text.lines() {
        let v: serde_json::Value = serde_json::from_str(line).unwrap();
        let fps = v["frames_per_s"].as_f64().unwrap();
        assert!(fps > 0.0 && fps < 1e5, "{line}");
    }
}
