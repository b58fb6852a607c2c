//! The command line under hostile and careless use: numeric flags out of range, closed pipes and
//! full devices, outputs that would destroy inputs or existing data, failed writes, poisoned
//! weights, and dataset reports that name what they found. Each test is one finding of a review
//! of the CLI as a demanding new user would use it.

use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};

const MODEL: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/clip_model/tiny.safetensors");
const PTH: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/clip_io/tiny_clip.pth");
const IMAGE: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/clip_io/image_rgb.png");
const BIN: &str = env!("CARGO_BIN_EXE_decisionnce");

fn run(args: &[&str]) -> Output {
    Command::new(BIN).args(args).output().expect("binary runs")
}

fn stderr(out: &Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

fn stdout(out: &Output) -> String {
    String::from_utf8_lossy(&out.stdout).into_owned()
}

fn ok(out: &Output) -> String {
    assert!(out.status.success(), "{}", stderr(out));
    stdout(out)
}

/// A failed exit (not a panic, not a signal) whose stderr holds every needle.
fn refused(out: &Output, needles: &[&str]) {
    let err = stderr(out);
    assert!(matches!(out.status.code(), Some(1) | Some(2)), "status {:?}: {err}", out.status);
    assert!(!err.contains("panicked"), "{err}");
    for n in needles {
        assert!(err.contains(n), "'{n}' not in: {err}");
    }
}

/// A fresh folder for one test.
fn dir(name: &str) -> PathBuf {
    let d = std::path::Path::new(env!("CARGO_TARGET_TMPDIR"))
        .join(format!("decisionnce-cli-hardening-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// A small synthetic dataset in the EPIC-KITCHENS layout.
fn dataset(name: &str) -> PathBuf {
    let root = dir(name).join("data");
    ok(&run(&["synth", "--out", s(&root), "--videos", "4", "--frames", "4", "--size", "16"]));
    root
}

#[test]
fn numeric_flags_out_of_range_are_refused_before_any_work() {
    // Used to divide by zero in the benchmark's shape arithmetic.
    refused(
        &run(&["bench", "avgpool", "--kernel", "0", "--channels", "4", "--hw", "8"]),
        &["--kernel", "at least 1"],
    );
    refused(&run(&["bench", "matmul", "--m", "4", "--n", "4", "--k", "4", "--runs", "0"]), &["--runs"]);
    refused(&run(&["bench", "batchnorm", "--channels", "0", "--hw", "4"]), &["--channels"]);
    // A negative number is a value to refuse, not an unknown flag.
    let out = run(&["bench", "matmul", "--m", "-1", "--n", "4", "--k", "4"]);
    refused(&out, &["--m", "'-1'"]);
    assert!(!stderr(&out).contains("unexpected argument"), "{}", stderr(&out));
    // Used to try to allocate the ids of a 10^11-token context.
    refused(&run(&["tokenize", "--context-length", "100000000000", "hi"]), &["context length", "65536"]);
}

#[test]
fn sizes_derived_from_flags_are_bounded() {
    let root = dataset("resolution");
    let csv = root.join("annotations.csv");
    let dump = root.join("dump");
    // Used to abort the process trying to allocate 240 GB for one contact sheet.
    let out = run(&[
        "data",
        "--data-root",
        s(&root),
        "--annotations",
        s(&csv),
        "--dump",
        s(&dump),
        "--resolution",
        "100000",
    ]);
    refused(&out, &["resolution", "4096"]);
    refused(
        &run(&[
            "bench",
            "loader",
            "--data-root",
            s(&root),
            "--annotations",
            s(&csv),
            "--resolution",
            "100000",
        ]),
        &["resolution"],
    );
}

#[test]
fn a_closed_pipe_ends_quietly_with_success() {
    // 20000 lines of ids are far more than a pipe buffers, so the writer meets the closed pipe.
    let d = dir("pipe");
    let lines = d.join("lines.txt");
    let text: String = (0..20000).map(|i| format!("pick up the cup number {i}\n")).collect();
    std::fs::write(&lines, text).unwrap();
    let mut child = Command::new(BIN)
        .args(["tokenize", "--lines", s(&lines)])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut first = [0u8; 16];
    child.stdout.as_mut().unwrap().read_exact(&mut first).unwrap();
    drop(child.stdout.take());
    let out = child.wait_with_output().unwrap();
    assert_eq!(&first[..6], b"49406 ");
    assert!(out.status.success(), "status {:?}: {}", out.status, stderr(&out));
    assert!(stderr(&out).is_empty(), "{}", stderr(&out));
}

#[test]
fn a_full_device_is_an_error_not_a_panic() {
    let full = std::fs::OpenOptions::new().write(true).open("/dev/full").unwrap();
    let out = Command::new(BIN).args(["tokenize", "hello"]).stdout(full).output().unwrap();
    assert_eq!(out.status.code(), Some(1), "{}", stderr(&out));
    refused(&out, &["standard output", "No space left"]);
}

#[test]
fn outputs_never_replace_their_inputs() {
    let d = dir("same");
    let model = d.join("model.safetensors");
    std::fs::copy(MODEL, &model).unwrap();
    let before = std::fs::read(&model).unwrap();
    refused(
        &run(&["embed", "--checkpoint", s(&model), "--text", "x", "--out", s(&model)]),
        &["refusing to overwrite"],
    );
    // The same file through another spelling of its path.
    let roundabout = d.join(".").join("model.safetensors");
    refused(&run(&["checkpoint", "convert", s(&model), s(&roundabout)]), &["refusing to overwrite"]);
    assert_eq!(std::fs::read(&model).unwrap(), before, "the input is untouched");
}

#[test]
fn an_interrupted_write_leaves_the_previous_file_whole() {
    let d = dir("atomic");
    let out = d.join("converted.safetensors");
    std::fs::write(&out, b"the previous contents").unwrap();
    // A file-size limit of 4 KiB kills the writer mid-file (SIGXFSZ), as a full disk or a crash
    // would stop it: the old file must survive.
    let status = Command::new("sh")
        .args(["-c", &format!("ulimit -f 4; exec {BIN} checkpoint convert {PTH} {}", s(&out))])
        .stderr(Stdio::null())
        .status()
        .unwrap();
    assert!(!status.success());
    assert_eq!(std::fs::read(&out).unwrap(), b"the previous contents");
    // A write that fails cleanly (the temporary's name is taken by a folder) removes nothing and
    // leaves no temporary behind.
    let tmp = d.join(".converted.safetensors.tmp");
    let _ = std::fs::remove_file(&tmp);
    std::fs::create_dir_all(&tmp).unwrap();
    refused(&run(&["checkpoint", "convert", PTH, s(&out)]), &[".converted.safetensors.tmp"]);
    assert_eq!(std::fs::read(&out).unwrap(), b"the previous contents");
    std::fs::remove_dir_all(&tmp).unwrap();
    ok(&run(&["checkpoint", "convert", PTH, s(&out)]));
    let names: Vec<String> = std::fs::read_dir(&d)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(names, ["converted.safetensors"], "no temporary is left");
}

#[test]
fn convert_keeps_the_model_only_unless_asked() {
    let d = dir("convert");
    let mut sd = decisionnce::clip::StateDict::load(MODEL).unwrap();
    let n = sd.len();
    sd.insert(
        "optimizer.exp_avg.ln_final.weight",
        decisionnce::clip::HostTensor::new(&[2], vec![0.0; 2]).unwrap(),
    );
    let with_moments = d.join("train.safetensors");
    sd.save_safetensors(&with_moments).unwrap();
    let out = d.join("model.safetensors");
    let printed = ok(&run(&["checkpoint", "convert", s(&with_moments), s(&out)]));
    assert!(printed.contains("1 optimizer tensors left out"), "{printed}");
    let converted = decisionnce::clip::StateDict::load(&out).unwrap();
    assert_eq!(converted.len(), n);
    assert!(!converted.contains("optimizer.exp_avg.ln_final.weight"));
    ok(&run(&["checkpoint", "convert", "--keep-optimizer", s(&with_moments), s(&out)]));
    assert_eq!(decisionnce::clip::StateDict::load(&out).unwrap().len(), n + 1);
}

#[test]
fn poisoned_weights_are_counted_and_warned_about() {
    let d = dir("nan");
    let mut sd = decisionnce::clip::StateDict::load(MODEL).unwrap();
    let w = sd.get("ln_final.weight").unwrap().clone();
    let mut data = w.data.clone();
    data[0] = f32::NAN;
    data[1] = f32::INFINITY;
    sd.insert("ln_final.weight", decisionnce::clip::HostTensor::new(&w.shape, data).unwrap());
    let path = d.join("poisoned.safetensors");
    sd.save_safetensors(&path).unwrap();
    let out = run(&["checkpoint", "inspect", "--brief", s(&path)]);
    assert!(stdout(&out).contains("non-finite: 1 tensors"), "{}", stdout(&out));
    assert!(stderr(&out).contains("ln_final.weight (2 values)"), "{}", stderr(&out));
    let clean = run(&["checkpoint", "inspect", "--brief", MODEL]);
    assert!(stdout(&clean).contains("non-finite: 0 tensors"), "{}", stdout(&clean));
    let out =
        run(&["embed", "--checkpoint", s(&path), "--image", IMAGE, "--out", s(&d.join("f.safetensors"))]);
    assert!(
        stderr(&out).contains("warning:") && stderr(&out).contains("ln_final.weight"),
        "{}",
        stderr(&out)
    );
}

#[test]
fn embed_says_what_it_wrote() {
    let d = dir("embed");
    let out = d.join("features.safetensors");
    let printed =
        ok(&run(&["embed", "--checkpoint", MODEL, "--image", IMAGE, "--image", IMAGE, "--out", s(&out)]));
    assert!(printed.contains("wrote") && printed.contains("image [2, "), "{printed}");
    assert!(printed.contains(s(&out)), "{printed}");
}

#[test]
fn synth_refuses_to_overwrite_a_dataset() {
    let root = dataset("synth");
    let csv = root.join("annotations.csv");
    std::fs::write(&csv, "kept").unwrap();
    let out = run(&["synth", "--out", s(&root), "--videos", "2", "--frames", "4", "--size", "16"]);
    refused(&out, &["not empty", "--overwrite"]);
    assert_eq!(std::fs::read_to_string(&csv).unwrap(), "kept");
    let out =
        run(&["synth", "--out", s(&root), "--videos", "2", "--frames", "4", "--size", "16", "--overwrite"]);
    ok(&out);
    assert_ne!(std::fs::read_to_string(&csv).unwrap(), "kept");
    // Progress goes to a log as plain lines: no carriage returns when stderr is not a terminal.
    assert!(!stderr(&out).contains('\r'), "{:?}", stderr(&out));
    assert!(stderr(&out).contains("writing videos: 2/2"), "{}", stderr(&out));
}

#[test]
fn data_names_the_frames_it_could_not_use() {
    let root = dataset("missing");
    let csv = root.join("annotations.csv");
    let video = std::fs::read_dir(&root).unwrap().map(|e| e.unwrap().path()).find(|p| p.is_dir()).unwrap();
    let mut frames: Vec<PathBuf> = std::fs::read_dir(&video).unwrap().map(|e| e.unwrap().path()).collect();
    frames.sort();
    std::fs::remove_file(&frames[1]).unwrap();
    std::fs::write(&frames[2], b"not a jpeg").unwrap();
    let out = run(&["data", "--data-root", s(&root), "--annotations", s(&csv)]);
    let text = ok(&out);
    assert!(text.contains("1 missing, 1 unreadable"), "{text}");
    assert!(text.contains(&format!("missing: {}", frames[1].display())), "{text}");
    assert!(text.contains(&format!("unreadable: {}", frames[2].display())), "{text}");
    // The count train starts from is named beside the usable one.
    assert!(text.contains("clips usable: 4 of the 4 train starts with"), "{text}");
    assert!(!stderr(&out).contains('\r'), "{:?}", stderr(&out));
}

#[test]
fn instructions_are_printed_with_control_characters_escaped() {
    let root = dataset("escape");
    let csv = root.join("annotations.csv");
    let text = std::fs::read_to_string(&csv).unwrap();
    let mut lines: Vec<String> = text.lines().map(str::to_owned).collect();
    // The narration is the header's `narration` column; put an escape sequence into every row.
    let col = lines[0].split(',').position(|c| c == "narration").unwrap();
    for line in lines.iter_mut().skip(1) {
        let mut fields: Vec<String> = line.split(',').map(str::to_owned).collect();
        fields[col] = format!("\x1b[2J{}", fields[col]);
        *line = fields.join(",");
    }
    std::fs::write(&csv, lines.join("\n") + "\n").unwrap();
    let dump = root.join("dump");
    let out = run(&[
        "data",
        "--data-root",
        s(&root),
        "--annotations",
        s(&csv),
        "--dump",
        s(&dump),
        "--samples",
        "1",
    ]);
    let printed = ok(&out);
    assert!(!printed.contains('\x1b'), "{printed:?}");
    assert!(printed.contains("\\u{1b}[2J"), "{printed}");
}

#[test]
fn data_counts_instructions_longer_than_the_context() {
    let root = dataset("overlong");
    let csv = root.join("annotations.csv");
    let text = std::fs::read_to_string(&csv).unwrap();
    let mut lines: Vec<String> = text.lines().map(str::to_owned).collect();
    let col = lines[0].split(',').position(|c| c == "narration").unwrap();
    let mut fields: Vec<String> = lines[1].split(',').map(str::to_owned).collect();
    fields[col] = "pick up the red cup and ".repeat(20);
    lines[1] = fields.join(",");
    std::fs::write(&csv, lines.join("\n") + "\n").unwrap();
    let printed = ok(&run(&["data", "--data-root", s(&root), "--annotations", s(&csv)]));
    assert!(printed.contains("instructions longer than the 77-token text context: 1"), "{printed}");
    assert!(printed.contains("pick up the red cup"), "{printed}");
}
