//! Data-parallel training over MPI on the software adapter (`cargo test --release --features mpi
//! --test mpi`; needs `mpirun`, OpenMPI's or MPICH's, on PATH):
//! - global negatives: 2 ranks x 8 segments give the loss and gradients of 1 process x 16, and
//!   the same weights after 3 Adam steps;
//! - local negatives: the mean of the two halves' losses and gradients, each computed alone;
//! - every collective (all-reduce, all-gather, reduce-scatter, broadcast, barrier) on known inputs;
//! - loss scaling: exact with no overflow, every step skipped when every gradient overflows;
//! - SIGTERM (or SIGINT) to every rank, as Slurm's `scancel` sends it, stops the run at one step on
//!   all of them with that step's checkpoint, and `--resume` continues from it;
//! - a rank killed mid-run stops `mpirun` within 60 s naming it, and `--resume` continues the run
//!   exactly (bit for bit; BatchNorm running statistics, averaged into the checkpoint and continued
//!   from the average, to rounding); resumed in one process instead, it computes the same losses.
//!
//! The rank side is the ignored test `mpi_rank`, which the first two start under `mpirun`.
#![cfg(feature = "mpi")]

use decisionnce::clip::config::ClipConfig;
use decisionnce::clip::model::ClipModel;
use decisionnce::clip::tokenizer::Tokenizer;
use decisionnce::data::loader::Batch;
use decisionnce::decisionnce::{Objective, Variant};
use decisionnce::dist::mpi::Mpi;
use decisionnce::dist::{Negatives, Parallel, shard, step};
use decisionnce::nn::RandomWeights;
use decisionnce::train::run::{batch_loss_and_grads, trainable_parameters};
use decisionnce::train::{Adam, AdamConfig};
use decisionnce::{Gpu, Tensor};
use rand::{Rng, SeedableRng};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

const BATCH: usize = 16;
const MICRO: usize = 4;
const STEPS: usize = 3;
/// Adam's learning rate in these runs: one where the three steps' loss falls (17.9, 12.1, 8.4).
/// At 1e-3 it fell and rose again (17.9, 11.3, 19.5 at logit scale 100), a trajectory so
/// sensitive that the all-reduce's order of sums, 4e-8 apart in the step-1 gradients, came out
/// 3e-4 apart in the step-3 loss once a kernel's rounding changed; here the runs agree to 1e-6.
const LR: f32 = 1e-4;
/// Adam's eps in these runs (see `record`).
const ADAM_EPS: f32 = 1e-3;
/// The output folder the rank test writes to, set by the test that starts it.
const OUT_VAR: &str = "DECISIONNCE_MPI_TEST_OUT";

/// The synthetic run's tiny model at 32 px, so the steps stay small.
fn config() -> ClipConfig {
    let mut c = ClipConfig::tiny();
    c.vision.image_resolution = 32;
    c
}

/// A fixed global batch of 16 two-frame segments with distinct instructions.
fn batch() -> Batch {
    let mut rng = rand::rngs::StdRng::seed_from_u64(7);
    let n = BATCH * 2 * 3 * 32 * 32;
    Batch {
        epoch: 0,
        index: 0,
        pixels: (0..n).map(|_| rng.random_range(-1.0..1.0)).collect(),
        shape: [BATCH, 2, 3, 32, 32],
        instructions: (0..BATCH).collect(),
        texts: (0..BATCH).map(|i| format!("move the block {i} steps to the left")).collect(),
        clips: (0..BATCH).collect(),
        frames: vec![vec![1, 2]; BATCH],
        crops: vec![Default::default(); BATCH],
    }
}

/// Losses of the 3 steps, the gradients of the first (flattened in parameter order) and the
/// weights after the third.
#[derive(Debug, PartialEq)]
struct Record {
    losses: Vec<f32>,
    grads: Vec<f32>,
    weights: Vec<f32>,
    /// Each parameter's name and size, in order (not written by the ranks: the same model's).
    names: Vec<(String, usize)>,
}

enum How<'a> {
    /// One rank of a data-parallel run.
    Rank(&'a Parallel<'a>),
    /// One process, the whole batch.
    Whole,
    /// One process, each half alone, losses and gradients averaged (what local negatives mean).
    Halves,
}

fn flat(ts: impl Iterator<Item = Tensor>) -> Vec<f32> {
    ts.flat_map(|t| t.to_vec().unwrap()).collect()
}

fn record(gpu: &Gpu, how: How) -> Record {
    let mut model = ClipModel::from_weights(&mut RandomWeights::new(gpu, 3), &config()).unwrap();
    model.set_train(true);
    // Adam's eps above the rounding noise of gradients that are zero or nearly so in exact
    // arithmetic (an attention key's bias does not move the softmax; a BatchNorm bias's gradient is
    // a channel sum of dy that mostly cancels): at the default 1e-6, Adam turns that noise into
    // steps of +-lr whose signs follow the order of the sums, whatever the implementation. At 1e-4
    // the BatchNorm biases still took 3e-3 of relative difference from rounding alone, 9.6e-5 over
    // all weights after 3 steps, with the step-1 gradients equal to 4.3e-8; at 1e-3, 2.2e-7.
    let adam = AdamConfig { eps: ADAM_EPS, ..AdamConfig::default() };
    let mut opt = Adam::new(trainable_parameters(&model), adam).unwrap();
    let tokenizer = Tokenizer::new().unwrap();
    let objective = Objective::new(Variant::T).with_frames(2).with_logit_scale(100.0);
    let batch = batch();
    let names = opt.params.iter().map(|p| (p.name.clone(), p.param.numel())).collect();
    let mut r = Record { losses: Vec::new(), grads: Vec::new(), weights: Vec::new(), names };
    for s in 0..STEPS {
        let loss = match &how {
            How::Rank(par) => step::loss_and_grads(
                par,
                &model,
                &tokenizer,
                (&objective.into(), None),
                &opt.params,
                &batch,
                MICRO,
                None,
            )
            .unwrap(),
            How::Whole => {
                batch_loss_and_grads(&model, &tokenizer, objective, &batch, MICRO).unwrap().item().unwrap()
            }
            How::Halves => {
                let mut sum: Vec<Vec<f32>> = Vec::new();
                let mut loss = 0.0;
                for h in 0..2 {
                    opt.zero_grad();
                    let half = shard(&batch, h * BATCH / 2..(h + 1) * BATCH / 2);
                    loss += batch_loss_and_grads(&model, &tokenizer, objective, &half, MICRO)
                        .unwrap()
                        .item()
                        .unwrap();
                    let grads = opt.params.iter().map(|p| p.param.grad().unwrap().to_vec().unwrap());
                    sum = if h == 0 {
                        grads.collect()
                    } else {
                        sum.iter()
                            .zip(grads)
                            .map(|(a, b)| a.iter().zip(b).map(|(x, y)| x + y).collect())
                            .collect()
                    };
                }
                for (p, g) in opt.params.iter().zip(&sum) {
                    let mean: Vec<f32> = g.iter().map(|x| x / 2.0).collect();
                    p.param.set_grad(Some(Tensor::from_slice(gpu, &mean, p.param.shape()).unwrap())).unwrap();
                }
                loss / 2.0
            }
        };
        r.losses.push(loss);
        if s == 0 {
            r.grads = flat(opt.params.iter().map(|p| p.param.grad().unwrap()));
        }
        opt.step(LR).unwrap();
        opt.zero_grad();
    }
    r.weights = flat(opt.params.iter().map(|p| p.param.clone()));
    r
}

fn write_record(path: &Path, r: &Record) {
    let all: Vec<f32> = r.losses.iter().chain(&r.grads).chain(&r.weights).copied().collect();
    std::fs::write(path, bytemuck::cast_slice::<f32, u8>(&all)).unwrap();
}

/// A record of the same model's sizes read back.
fn read_record(path: &Path, like: &Record) -> Record {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let all: Vec<f32> = bytemuck::pod_collect_to_vec(&bytes);
    let (l, g) = (like.losses.len(), like.grads.len());
    assert_eq!(all.len(), l + g + like.weights.len(), "{}: size", path.display());
    Record {
        losses: all[..l].to_vec(),
        grads: all[l..l + g].to_vec(),
        weights: all[l + g..].to_vec(),
        names: like.names.clone(),
    }
}

fn gpu() -> Gpu {
    Gpu::from_env().expect("an adapter (install mesa-vulkan-drivers libvulkan1)")
}

/// `mpirun` for 2 ranks on this machine, as root too, with more ranks than cores allowed.
/// One software-adapter thread per rank and yielding while idle keep two ranks from starving
/// each other on a small machine.
fn mpirun() -> Command {
    let mut c = Command::new("mpirun");
    c.args(["-np", "2", "--allow-run-as-root", "--oversubscribe", "--mca", "mpi_yield_when_idle", "1"])
        .args(["-x", "LP_NUM_THREADS=1", "-x", "DECISIONNCE_ADAPTER=software"]);
    c
}

fn temp(name: &str) -> PathBuf {
    let dir = std::path::Path::new(env!("CARGO_TARGET_TMPDIR"))
        .join(format!("decisionnce-mpi-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// The records of the two ranks' runs (global, then local negatives), from one `mpirun`.
fn ranked() -> &'static (PathBuf, PathBuf) {
    static RUN: OnceLock<(PathBuf, PathBuf)> = OnceLock::new();
    RUN.get_or_init(|| {
        let out = temp("ranks");
        let status = mpirun()
            .env(OUT_VAR, &out)
            .args(["-x", OUT_VAR])
            .arg(std::env::current_exe().unwrap())
            .args(["--ignored", "--exact", "mpi_rank", "--test-threads", "1", "--nocapture"])
            .status()
            .expect("mpirun on PATH (apt-get install openmpi-bin)");
        assert!(status.success(), "mpirun: {status}");
        (out.join("global.bin"), out.join("local.bin"))
    })
}

#[test]
#[ignore = "one rank of the other tests' mpirun"]
fn mpi_rank() {
    let Some(out) = std::env::var_os(OUT_VAR) else { return };
    let mpi = Mpi::init().unwrap();
    let collectives = exercise_collectives(&mpi);
    if decisionnce::dist::Collective::rank(&mpi) == 0 {
        std::fs::write(Path::new(&out).join("collectives.json"), collectives.to_string()).unwrap();
    }
    let g = gpu();
    for (negatives, file) in [(Negatives::Global, "global.bin"), (Negatives::Local, "local.bin")] {
        // Small buckets, so several are exchanged with their readbacks overlapping.
        let par = Parallel { group: &mpi, negatives, bucket_floats: 100_000 };
        let r = record(&g, How::Rank(&par));
        if par.lead() {
            write_record(&Path::new(&out).join(file), &r);
        }
    }
}

/// Rank r's input to every collective: 6 values, r * 10 + i.
fn rank_input(rank: usize) -> Vec<f32> {
    (0..6).map(|i| (rank * 10 + i) as f32).collect()
}

/// Every operation of the `Collective` interface on known inputs, as rank `mpi.rank()` sees
/// them (rank 0 writes them for the test below).
fn exercise_collectives(mpi: &Mpi) -> serde_json::Value {
    use decisionnce::dist::Collective;
    let mine = rank_input(mpi.rank());
    let mut summed = mine.clone();
    mpi.all_reduce_sum(&mut summed).unwrap();
    let gathered = mpi.all_gather(&mine).unwrap();
    let scattered = mpi.reduce_scatter_sum(&mine).unwrap();
    let mut from_one = mine.clone();
    mpi.broadcast(&mut from_one, 1).unwrap();
    mpi.barrier().unwrap();
    let uneven = mpi.reduce_scatter_sum(&mine[..5]).is_err();
    let bad_root = mpi.broadcast(&mut from_one.clone(), 2).is_err();
    serde_json::json!({
        "size": mpi.size(),
        "all_reduce": summed,
        "all_gather": gathered,
        "reduce_scatter": scattered,
        "broadcast_from_1": from_one,
        "uneven_reduce_scatter_refused": uneven,
        "broadcast_from_a_missing_rank_refused": bad_root,
    })
}

/// All-reduce, all-gather, reduce-scatter, broadcast and barrier over two ranks give their
/// definitions on known inputs, and the interface refuses a reduce-scatter that does not split
/// evenly and a root that does not exist.
#[test]
fn collectives_over_two_ranks_match_their_definitions() {
    let out = ranked().0.parent().unwrap().join("collectives.json");
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out).unwrap()).unwrap();
    let floats = |key: &str| -> Vec<f32> {
        v[key].as_array().unwrap().iter().map(|x| x.as_f64().unwrap() as f32).collect()
    };
    let (r0, r1) = (rank_input(0), rank_input(1));
    let sum: Vec<f32> = r0.iter().zip(&r1).map(|(a, b)| a + b).collect();
    assert_eq!(v["size"], 2);
    assert_eq!(floats("all_reduce"), sum);
    assert_eq!(floats("all_gather"), [r0.clone(), r1.clone()].concat(), "rank 0's part, then rank 1's");
    assert_eq!(floats("reduce_scatter"), sum[..3].to_vec(), "rank 0 holds the first half of the sum");
    assert_eq!(floats("broadcast_from_1"), r1);
    assert_eq!(v["uneven_reduce_scatter_refused"], true);
    assert_eq!(v["broadcast_from_a_missing_rank_refused"], true);
}

fn norm(v: &[f32]) -> f64 {
    v.iter().map(|&x| (x as f64) * (x as f64)).sum::<f64>().sqrt()
}

/// |got - want| within `rtol` of |want| in norm, over all parameters; a failure names the
/// parameters that differ most.
fn assert_near(what: &str, got: &[f32], want: &[f32], names: &[(String, usize)], rtol: f64) {
    let diff: Vec<f32> = got.iter().zip(want).map(|(a, b)| a - b).collect();
    let (off, size) = (norm(&diff), norm(want));
    if off <= rtol * size {
        return;
    }
    let mut at = 0;
    let mut worst: Vec<(f64, &str)> = names
        .iter()
        .map(|(n, len)| {
            at += len;
            (norm(&diff[at - len..at]) / norm(&want[at - len..at]).max(1e-30), n.as_str())
        })
        .collect();
    worst.sort_by(|a, b| b.0.total_cmp(&a.0));
    worst.truncate(5);
    panic!("{what}: off by {off:.3e} of {size:.3e} (relative {:.2e}); most: {worst:?}", off / size);
}

fn compare(ranked: &Record, alone: &Record) {
    for (i, (a, b)) in ranked.losses.iter().zip(&alone.losses).enumerate() {
        assert!((a - b).abs() <= 1e-5 * b.abs(), "loss of step {}: {a} over the ranks, {b} alone", i + 1);
    }
    assert_near("gradients of step 1", &ranked.grads, &alone.grads, &alone.names, 1e-5);
    assert_near("weights after 3 Adam steps", &ranked.weights, &alone.weights, &alone.names, 1e-5);
}

#[test]
fn global_negatives_over_two_ranks_equal_one_process_at_the_whole_batch() {
    let alone = record(&gpu(), How::Whole);
    compare(&read_record(&ranked().0, &alone), &alone);
}

#[test]
fn local_negatives_average_the_halves_computed_alone() {
    let alone = record(&gpu(), How::Halves);
    compare(&read_record(&ranked().1, &alone), &alone);
}

/// `decisionnce train` on the synthetic videos, 2 ranks, as far as `steps`.
fn train(out: &Path, steps: u64, resume: bool) -> Command {
    let mut c = mpirun();
    c.arg(env!("CARGO_BIN_EXE_decisionnce"));
    train_args(c, out, steps, resume)
}

/// The same run in one process, without `mpirun`.
fn train_alone(out: &Path, steps: u64, resume: bool) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_decisionnce"));
    c.env("LP_NUM_THREADS", "1").env("DECISIONNCE_ADAPTER", "software");
    train_args(c, out, steps, resume)
}

/// `c` (the binary, under `mpirun` or not) with the run's arguments.
fn train_args(mut c: Command, out: &Path, steps: u64, resume: bool) -> Command {
    c.args(["train", "--model", "tiny", "--batch-size", "8", "--micro-batch", "4", "--save-every", "2"])
        .args([
            "--eval-videos",
            "0",
            "--threads",
            "1",
            "--negatives",
            "global",
            "--steps",
            &steps.to_string(),
        ])
        .arg("--out")
        .arg(out);
    if resume {
        c.arg("--resume");
    }
    c
}

/// The ranks `mpirun` (process `parent`) started: (rank, pid).
fn ranks_of(parent: u32) -> Vec<(String, u32)> {
    let mut out = Vec::new();
    for entry in std::fs::read_dir("/proc").unwrap().flatten() {
        let Some(pid) = entry.file_name().to_str().and_then(|s| s.parse::<u32>().ok()) else { continue };
        let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap_or_default();
        // The parent pid is the second field after the command name's closing parenthesis.
        let ppid =
            stat.rsplit_once(')').and_then(|(_, rest)| rest.split_whitespace().nth(1)?.parse::<u32>().ok());
        if ppid != Some(parent) {
            continue;
        }
        let env = std::fs::read(format!("/proc/{pid}/environ")).unwrap_or_default();
        for var in env.split(|&b| b == 0) {
            if let Some(rank) = var.strip_prefix(b"OMPI_COMM_WORLD_RANK=") {
                out.push((String::from_utf8_lossy(rank).into_owned(), pid));
            }
        }
    }
    out
}

/// The run's step-2 checkpoint, once it exists (the run must still be going until then).
fn wait_for_first_checkpoint(run: &mut std::process::Child, out: &Path) -> PathBuf {
    let first = out.join("step-00000002.safetensors");
    let t0 = Instant::now();
    while !first.exists() {
        assert!(t0.elapsed() < Duration::from_secs(300), "no checkpoint after 300 s");
        assert!(run.try_wait().unwrap().is_none(), "the run ended before its first checkpoint");
        std::thread::sleep(Duration::from_millis(20));
    }
    first
}

fn metrics(out: &Path) -> Vec<String> {
    let text = std::fs::read_to_string(out.join("metrics.jsonl")).unwrap();
    // The loss of each step (times differ from run to run).
    text.lines()
        .map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).unwrap();
            format!("{} {}", v["step"], v["loss"])
        })
        .collect()
}

#[test]
fn sigterm_to_every_rank_checkpoints_one_step_and_resume_continues() {
    let out = temp("sigterm").join("run");
    let mut run = train(&out, 40, false).stderr(Stdio::piped()).stdout(Stdio::null()).spawn().unwrap();
    wait_for_first_checkpoint(&mut run, &out);
    let ranks = ranks_of(run.id());
    assert_eq!(ranks.len(), 2, "{ranks:?}");
    let sent = Instant::now();
    for (_, pid) in &ranks {
        assert!(Command::new("kill").args(["-TERM", &pid.to_string()]).status().unwrap().success());
    }
    let status = loop {
        if let Some(s) = run.try_wait().unwrap() {
            break s;
        }
        assert!(sent.elapsed() < Duration::from_secs(60), "mpirun still running 60 s after SIGTERM");
        std::thread::sleep(Duration::from_millis(100));
    };
    let mut stderr = String::new();
    std::io::Read::read_to_string(run.stderr.as_mut().unwrap(), &mut stderr).unwrap();
    assert_eq!(status.code(), Some(130), "{stderr}");
    assert!(stderr.contains("interrupted: finishing the current step"), "{stderr}");
    // Every rank stopped after the same step, and rank 0 saved it.
    let done = metrics(&out).len() as u64;
    assert!((2..40).contains(&done), "{done} steps");
    let (_, state) =
        decisionnce::train::checkpoint::load(&out.join(format!("step-{done:08}.safetensors"))).unwrap();
    assert_eq!(state["step"].as_u64(), Some(done), "{state}");
    assert!(train(&out, done + 1, true).stderr(Stdio::null()).status().unwrap().success());
    assert_eq!(metrics(&out).len() as u64, done + 1);
    std::fs::remove_dir_all(out.parent().unwrap()).unwrap();
}

#[test]
fn a_killed_rank_stops_the_run_and_resume_continues_it_exactly() {
    let base = temp("kill");
    let (whole, cut) = (base.join("whole"), base.join("cut"));
    assert!(train(&whole, 6, false).stderr(Stdio::null()).status().unwrap().success());

    let mut run = train(&cut, 6, false).stderr(Stdio::piped()).stdout(Stdio::null()).spawn().unwrap();
    let first = wait_for_first_checkpoint(&mut run, &cut);
    let ranks = ranks_of(run.id());
    let (_, victim) =
        ranks.iter().find(|(r, _)| r == "1").unwrap_or_else(|| panic!("rank 1 among {ranks:?}"));
    let killed_at = Instant::now();
    assert!(Command::new("kill").args(["-9", &victim.to_string()]).status().unwrap().success());
    let status = loop {
        if let Some(s) = run.try_wait().unwrap() {
            break s;
        }
        assert!(killed_at.elapsed() < Duration::from_secs(60), "mpirun still running 60 s after a rank died");
        std::thread::sleep(Duration::from_millis(100));
    };
    assert!(!status.success(), "mpirun exits non-zero when a rank dies");
    let mut stderr = String::new();
    std::io::Read::read_to_string(run.stderr.as_mut().unwrap(), &mut stderr).unwrap();
    assert!(stderr.contains("rank 1") || stderr.contains("rank: 1"), "the message names the rank: {stderr}");
    // The checkpoint written before the kill is whole.
    decisionnce::train::checkpoint::load(&first).unwrap();
    // A copy of the cut run, to resume with another number of ranks below.
    let alone = base.join("alone");
    std::fs::create_dir_all(&alone).unwrap();
    for entry in std::fs::read_dir(&cut).unwrap().flatten() {
        if entry.file_type().unwrap().is_file() {
            std::fs::copy(entry.path(), alone.join(entry.file_name())).unwrap();
        }
    }

    assert!(train(&cut, 6, true).stderr(Stdio::null()).status().unwrap().success());
    assert_eq!(metrics(&cut), metrics(&whole), "the resumed run's losses");
    let last = "step-00000006.safetensors";
    let (a, _) = decisionnce::train::checkpoint::load(&cut.join(last)).unwrap();
    let (b, _) = decisionnce::train::checkpoint::load(&whole.join(last)).unwrap();
    assert_eq!(a.len(), b.len());
    for ((na, ta), (nb, tb)) in a.iter().zip(&b) {
        assert_eq!(na, nb);
        if na.ends_with(".running_mean") || na.ends_with(".running_var") {
            // Averaged into the checkpoint and continued from the average on every rank, against
            // continued per rank and averaged at the end: the same for an exponential average,
            // up to rounding.
            let off = ta.data.iter().zip(&tb.data).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max);
            let size = tb.data.iter().map(|b| b.abs()).fold(0.0, f32::max);
            assert!(off <= 1e-5 * size, "{na}: off by {off:e} of {size:e} after the resume");
        } else {
            assert!(ta.data == tb.data, "{na} differs after the resume");
        }
    }

    // Resumed in one process instead of two ranks: with global negatives and micro-batches of a
    // rank's share, each step computes the same loss (BatchNorm sees the same micro-batches), up
    // to the order of the sums.
    assert!(train_alone(&alone, 6, true).stderr(Stdio::null()).status().unwrap().success());
    let losses = |out: &Path| -> Vec<(u64, f64)> {
        metrics(out)
            .iter()
            .map(|l| {
                let (step, loss) = l.split_once(' ').unwrap();
                (step.parse().unwrap(), loss.parse().unwrap())
            })
            .collect()
    };
    let (one, two) = (losses(&alone), losses(&whole));
    assert_eq!(one.len(), two.len(), "steps logged after resuming in one process: {one:?}");
    for ((s1, l1), (s2, l2)) in one.iter().zip(&two) {
        assert_eq!(s1, s2);
        assert!((l1 - l2).abs() <= 1e-4 * l2.abs().max(1.0), "step {s1}: loss {l1} alone, {l2} on two ranks");
    }
    let _ = std::fs::remove_dir_all(&base);
}

/// Loss scaling over two ranks: the scaled gradients are what is exchanged, so with no overflow
/// the dynamic run is the unscaled one bit for bit (the unscale by a power of two is exact), with
/// the scale in its metrics; a fixed scale that overflows every gradient skips every step (Adam's
/// moments stay zero).
#[test]
fn loss_scaling_over_two_ranks_is_exact_and_skips_overflows() {
    use decisionnce::train::checkpoint;
    let base = temp("lossscale");
    let run = |name: &str, scale: &str| {
        let out = base.join(name);
        let mut c = train(&out, 2, false);
        c.args(["--loss-scale", scale]);
        assert!(c.stderr(Stdio::null()).status().unwrap().success(), "--loss-scale {scale}");
        checkpoint::load(&out.join("step-00000002.safetensors")).unwrap()
    };
    let (plain, _) = run("none", "none");
    let (scaled, state) = run("dynamic", "dynamic");
    assert_eq!(metrics(&base.join("none")), metrics(&base.join("dynamic")), "the losses");
    assert_eq!(state["loss_scaler"]["skipped_steps"], 0, "{state}");
    assert_eq!(plain.len(), scaled.len());
    for ((na, ta), (_, tb)) in plain.iter().zip(&scaled) {
        assert!(ta.data == tb.data, "{na} differs with the loss scaled");
    }
    let (overflowed, state) = run("overflow", "1e38");
    assert_eq!(state["loss_scaler"]["skipped_steps"], 2, "{state}");
    for (name, t) in overflowed.iter().filter(|(n, _)| n.starts_with("optimizer.")) {
        assert!(t.data.iter().all(|&x| x == 0.0), "{name} moved on a skipped step");
    }
    let _ = std::fs::remove_dir_all(&base);
}
