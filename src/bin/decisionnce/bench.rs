//! `decisionnce bench`: kernel benchmarks on the chosen adapter.

use crate::flags;
use crate::output::status;
use clap::{Args, Subcommand};
use decisionnce::bench::attention::{self as attn, AttentionImpl, AttentionShape};
use decisionnce::bench::clip::{self as clip_bench, ClipShape, TowerRun};
use decisionnce::bench::conv::NormFusion;
use decisionnce::bench::profile::{ProfileConfig, StepProfile};
use decisionnce::bench::train::{self as train_bench, TrainBenchConfig};
use decisionnce::bench::{BenchConfig, BenchResult, conv, kernels, objective};
use decisionnce::decisionnce::{LossName, Variant};
use decisionnce::gpu::ProfileGrain;
use decisionnce::ops::attention::{self, AttentionKernel};
use decisionnce::ops::{BatchNormKernel, Conv2dKernel, MatmulKernel, MatmulOptions};
use decisionnce::train::LossScale;
use decisionnce::{AdapterChoice, Dtype, Error, Gpu, Result};

#[derive(Args)]
pub struct BenchArgs {
    #[command(subcommand)]
    what: What,
    /// One JSON object per line instead of a table.
    #[arg(long, global = true)]
    json: bool,
    /// Timed runs per benchmark (the median is reported).
    #[arg(long, value_parser = flags::at_least_one, global = true, default_value_t = 7)]
    runs: usize,
    /// Untimed runs first (pipeline compilation, caches).
    #[arg(long, global = true, default_value_t = 2)]
    warmup: usize,
    /// Time with the host clock (record + submit + wait) even when GPU timestamps exist.
    #[arg(long, global = true)]
    wall_clock: bool,
    /// Storage precision of the operands: f32, or f16 (accumulating in f32; needs SHADER_F16,
    /// see `info`). Every kernel benchmark has it; `infonce` (the objective stays f32),
    /// `conv2d --vs-gemm`, `dispatch`, `loader` and `allreduce` refuse f16.
    #[arg(long, global = true, default_value = "f32", value_parser = Dtype::parse)]
    precision: Dtype,
}

#[derive(Subcommand)]
enum What {
    /// C = op(A) op(B). With no shape, the suite of squares and transformer shapes.
    Matmul(MatmulArgs),
    /// The DecisionNCE loss, forward and backward (GFLOP/s counts the similarity matmuls).
    Infonce(InfonceArgs),
    /// conv2d (NCHW) forward or backward. With no shape, representative RN50 layers.
    Conv2d(Conv2dArgs),
    /// batchnorm2d forward (train mode with running statistics, or --eval) or backward. With
    /// no shape, RN50's batchnorm inputs.
    Batchnorm(BatchnormArgs),
    /// Average pooling with kernel = stride, forward or backward. With no shape, RN50's
    /// AvgPool2d(2) inputs.
    Avgpool(AvgpoolArgs),
    /// CLIP's encoders with random weights: images/s of the vision tower (eval-mode forward,
    /// or train-mode forward + backward) and sequences/s of the text tower.
    Clip(ClipArgs),
    /// Whole training steps of `decisionnce train` (gradient-cached loss and gradients, Adam) on
    /// random weights and pixels: steps/s, frames/s, and the share of each step spent recording
    /// dispatches versus waiting on the device.
    Train(TrainArgs),
    /// Fused multi-head attention (Q, K, V as [batch, heads, len, dim]). With no shape, the text
    /// tower and RN50 attention-pool shapes.
    Attention(AttentionArgs),
    /// Layer norm over the last dimension of [rows, width]. With no shape, the text tower's.
    Layernorm(LayernormArgs),
    /// Softmax over the last dimension of [rows, width]. With no shape, the attention scores of
    /// the text tower and the attention pool.
    Softmax(SoftmaxArgs),
    /// Host cost per recorded dispatch; one submit for many dispatches against one each.
    Dispatch(DispatchArgs),
    /// Data loader: segments/s and frames/s of JPEG decode + augment (no GPU).
    Loader(LoaderArgs),
    /// The gradient all-reduce of data-parallel training (run it under `mpirun -np N`): its
    /// time for RN50's gradients in the training run's buckets, on host buffers and from and to
    /// the device.
    Allreduce(AllreduceArgs),
}

#[derive(Args)]
struct AllreduceArgs {
    /// Floats exchanged (default: RN50's parameter count).
    #[arg(long, value_parser = flags::at_least_one)]
    floats: Option<usize>,
    /// Floats per bucket (default: the training run's, 25 MiB).
    #[arg(long, value_parser = flags::at_least_one)]
    bucket_floats: Option<usize>,
    /// Only the host-buffer exchange (no adapter opened).
    #[arg(long)]
    host_only: bool,
}
#[derive(Args)]
struct MatmulArgs {
    #[arg(long, value_parser = flags::at_least_one)]
    m: Option<usize>,
    #[arg(long, value_parser = flags::at_least_one)]
    n: Option<usize>,
    #[arg(long, value_parser = flags::at_least_one)]
    k: Option<usize>,
    /// Independent matrices in the batch.
    #[arg(long, value_parser = flags::at_least_one, default_value_t = 1)]
    batch: usize,
    /// A is stored transposed ([K, M]).
    #[arg(long)]
    trans_a: bool,
    /// B is stored transposed ([N, K]).
    #[arg(long)]
    trans_b: bool,
    /// Kernel family: subgroup, regblock or tiled (default: the adapter's choice).
    #[arg(long, value_parser = MatmulKernel::parse)]
    kernel: Option<MatmulKernel>,
}

#[derive(Args)]
struct InfonceArgs {
    #[arg(long, value_parser = flags::at_least_one, default_value_t = 1024)]
    batch: usize,
    #[arg(long, value_parser = flags::at_least_one, default_value_t = 1024)]
    dim: usize,
    /// decisionnce-t (t), decisionnce-p (p) or clip.
    #[arg(long, default_value = "t", value_parser = Variant::parse)]
    variant: Variant,
    /// Frames per segment.
    #[arg(long, value_parser = flags::at_least_one, default_value_t = 2)]
    frames: usize,
}

#[derive(Args)]
struct Conv2dArgs {
    /// Images in the batch (also the batch of the RN50 suite).
    #[arg(long, value_parser = flags::at_least_one)]
    batch: Option<usize>,
    #[arg(long, value_parser = flags::at_least_one)]
    cin: Option<usize>,
    #[arg(long, value_parser = flags::at_least_one)]
    cout: Option<usize>,
    /// Input height and width.
    #[arg(long, value_parser = flags::at_least_one)]
    hw: Option<usize>,
    /// Kernel height and width.
    #[arg(long, value_parser = flags::at_least_one)]
    kernel: Option<usize>,
    #[arg(long, value_parser = flags::at_least_one, default_value_t = 1)]
    stride: usize,
    #[arg(long, default_value_t = 0)]
    pad: usize,
    /// Time the data and weight gradients (each alone) instead of the forward pass.
    #[arg(long)]
    backward: bool,
    /// The tiny model's convolutions instead of RN50's (batch: images, default 128 as in a
    /// training step of 64 two-frame segments).
    #[arg(long)]
    tiny: bool,
    /// Kernel family: subgroup or tiled (default: the adapter's choice).
    #[arg(long, value_parser = Conv2dKernel::parse)]
    variant: Option<Conv2dKernel>,
    /// Also time the GEMM of the forward's size (M = cout, N = batch*oh*ow, K = cin*k*k),
    /// alternating with the convolution.
    #[arg(long)]
    vs_gemm: bool,
    /// Also time the forward that sums its output's per-channel moments in its stores (what a
    /// train-mode BatchNorm after it takes instead of reading the output again), alternating
    /// with the plain forward.
    #[arg(long, conflicts_with_all = ["vs_gemm", "backward"])]
    moments: bool,
}

#[derive(Args)]
struct BatchnormArgs {
    #[arg(long, value_parser = flags::at_least_one)]
    batch: Option<usize>,
    #[arg(long, value_parser = flags::at_least_one)]
    channels: Option<usize>,
    /// Input height and width.
    #[arg(long, value_parser = flags::at_least_one)]
    hw: Option<usize>,
    /// Eval mode: normalise with the running statistics.
    #[arg(long)]
    eval: bool,
    /// Time the input, weight and bias gradients instead of the forward pass.
    #[arg(long)]
    backward: bool,
    /// Reduction variant: subgroup or workgroup (default: the adapter's choice).
    #[arg(long, value_parser = BatchNormKernel::parse)]
    variant: Option<BatchNormKernel>,
    /// A fused train-mode chain instead of the plain norm: relu-pool (avg_pool2d(relu(bn(x)), 2);
    /// H even and W a multiple of 4) or pair (relu(bn(x) + bn2(x2)), two inputs of the shape).
    #[arg(long, value_parser = NormFusion::parse)]
    fused: Option<NormFusion>,
}

#[derive(Args)]
struct AvgpoolArgs {
    #[arg(long, value_parser = flags::at_least_one)]
    batch: Option<usize>,
    #[arg(long, value_parser = flags::at_least_one)]
    channels: Option<usize>,
    /// Input height and width.
    #[arg(long, value_parser = flags::at_least_one)]
    hw: Option<usize>,
    /// Window size and stride.
    #[arg(long, value_parser = flags::at_least_one, default_value_t = 2)]
    kernel: usize,
    #[arg(long)]
    backward: bool,
}

#[derive(Args)]
struct ClipArgs {
    /// tiny (the synthetic training run's model) or rn50.
    #[arg(long, default_value = "tiny", value_parser = ClipShape::parse)]
    model: ClipShape,
    /// Images (and text sequences) per run.
    #[arg(long, value_parser = flags::at_least_one, default_value_t = 2)]
    batch: usize,
    /// Time forward and backward to every parameter.
    #[arg(long)]
    backward: bool,
    /// Which tower: vision, text or both.
    #[arg(long, default_value = "both")]
    tower: String,
    /// Time, dispatches and bytes bound per kernel family over `--runs` steps instead (GPU
    /// timestamps where the adapter has them; `--wall-clock` submits per family group).
    #[arg(long)]
    profile: bool,
    /// The profile's rows: family, kernel (each program variant and entry point, to see which
    /// variant inside a family costs the time), or shape (each kernel at each launch shape: a
    /// matmul's batch x M x N x K, a convolution's geometry, a norm's input, an elementwise
    /// op's output; to see which layer costs it).
    #[arg(long, requires = "profile", default_value = "family", value_parser = parse_grain)]
    profile_by: ProfileGrain,
}

#[derive(Args)]
struct TrainArgs {
    /// tiny (the synthetic run's model), rn50 or rn101.
    #[arg(long, default_value = "tiny")]
    model: String,
    /// Segments per step (default: 64 for tiny, 8 for rn50).
    #[arg(long, value_parser = flags::at_least_one)]
    batch: Option<usize>,
    /// Segments per forward pass (default: the whole batch).
    #[arg(long, value_parser = flags::at_least_one)]
    micro_batch: Option<usize>,
    /// Frames per segment (the baselines draw their own).
    #[arg(long, value_parser = flags::at_least_one, default_value_t = 2)]
    frames: usize,
    /// decisionnce-t, decisionnce-p or clip, or a baseline: vip, liv, r3m (settings as `train`'s).
    #[arg(long, default_value = "decisionnce-t", value_parser = LossName::parse)]
    loss: LossName,
    #[command(flatten)]
    baseline: crate::train::BaselineArgs,
    /// Loss scaling as `train --loss-scale` (dynamic, a fixed scale, or none), to time its
    /// non-finite check and on-device decision.
    #[arg(long, value_name = "dynamic|none|S", default_value = "none", value_parser = LossScale::parse)]
    loss_scale: LossScale,
    /// Time, dispatches and bytes bound per kernel family over `--runs` steps instead (GPU
    /// timestamps where the adapter has them; `--wall-clock` submits per family group).
    #[arg(long)]
    profile: bool,
    /// The profile's rows: family, kernel (each program variant and entry point, to see which
    /// variant inside a family costs the time), or shape (each kernel at each launch shape: a
    /// matmul's batch x M x N x K, a convolution's geometry, a norm's input, an elementwise
    /// op's output; to see which layer costs it).
    #[arg(long, requires = "profile", default_value = "family", value_parser = parse_grain)]
    profile_by: ProfileGrain,
}

#[derive(Args)]
struct AttentionArgs {
    #[arg(long, value_parser = flags::at_least_one)]
    batch: Option<usize>,
    #[arg(long, value_parser = flags::at_least_one)]
    heads: Option<usize>,
    #[arg(long, value_parser = flags::at_least_one)]
    len: Option<usize>,
    /// Keys per query (default: --len; the attention pool has 1 query over 50 keys).
    #[arg(long, value_parser = flags::at_least_one)]
    keys: Option<usize>,
    #[arg(long, value_parser = flags::at_least_one)]
    dim: Option<usize>,
    /// Causal mask (the text tower's).
    #[arg(long)]
    causal: bool,
    /// The same maths as separate matmul, softmax, matmul ops.
    #[arg(long, conflicts_with = "compare")]
    unfused: bool,
    /// Run fused and unfused and report the speed-up.
    #[arg(long)]
    compare: bool,
    /// Time forward + backward.
    #[arg(long)]
    backward: bool,
    /// Fused kernel family: subgroup, tiled or short (default: the adapter's choice for the
    /// shape; on CPU adapters short for unmasked heads of at most 8 query rows)
    #[arg(long, value_parser = AttentionKernel::parse)]
    kernel: Option<AttentionKernel>,
    /// How Q, K, V and O are stored: heads-major ([batch, heads, len, dim]), token-major
    /// ([batch, len, heads, dim], as projections leave them: the attention pool's) or packed (one
    /// [batch, len, 3, heads, dim] projection read in place: the text tower's; needs --keys =
    /// --len). --unfused runs heads-major only; --compare times the fused kernels in this layout
    /// against the unfused heads-major composition
    #[arg(long, default_value = "heads-major", value_parser = attn::AttentionLayout::parse)]
    layout: attn::AttentionLayout,
}

#[derive(Args)]
struct LayernormArgs {
    #[arg(long, value_parser = flags::at_least_one)]
    rows: Option<usize>,
    #[arg(long, value_parser = flags::at_least_one)]
    width: Option<usize>,
    /// Time forward + backward.
    #[arg(long)]
    backward: bool,
}

#[derive(Args)]
struct SoftmaxArgs {
    #[arg(long, value_parser = flags::at_least_one)]
    rows: Option<usize>,
    #[arg(long, value_parser = flags::at_least_one)]
    width: Option<usize>,
    /// Scaled, causally masked scores: rows come in blocks of `width` queries.
    #[arg(long)]
    causal: bool,
    /// Time forward + backward.
    #[arg(long)]
    backward: bool,
}

#[derive(Args)]
struct DispatchArgs {
    #[arg(long, value_parser = flags::at_least_one, default_value_t = 2000)]
    count: usize,
}

#[derive(Args)]
struct LoaderArgs {
    #[arg(long)]
    data_root: std::path::PathBuf,
    #[arg(long)]
    annotations: std::path::PathBuf,
    /// Loader threads (default: 1, then every core).
    #[arg(long, value_parser = flags::at_least_one)]
    threads: Option<usize>,
    #[arg(long, value_parser = flags::at_least_one, default_value_t = 32)]
    batch_size: usize,
    /// Batches timed per thread count.
    #[arg(long, value_parser = flags::at_least_one, default_value_t = 12)]
    batches: usize,
    #[arg(long, value_parser = flags::at_least_one, default_value_t = 2)]
    frames: usize,
    #[arg(long, value_parser = flags::at_least_one, default_value_t = 224)]
    resolution: usize,
}

fn bench_loader(args: &LoaderArgs, warmup: usize, json: bool) -> Result<()> {
    use decisionnce::data::{Augment, Dataset, LoaderConfig};
    let data = std::sync::Arc::new(Dataset::open_epic(&args.data_root, &args.annotations)?);
    let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    let counts = match args.threads {
        Some(t) => vec![t.max(1)],
        None if cores > 1 => vec![1, cores],
        None => vec![1],
    };
    if !json {
        outln!("{}", data.name())?;
    }
    for threads in counts {
        let cfg = LoaderConfig {
            batch_size: args.batch_size,
            frames: args.frames,
            augment: Augment::with_resolution(args.resolution),
            threads,
            prefetch: 2,
            ..LoaderConfig::default()
        };
        let r = decisionnce::bench::loader::loader(data.clone(), cfg, warmup, args.batches)?;
        outln!("{}", if json { r.to_json() } else { r.to_line() })?;
    }
    Ok(())
}

fn bench_allreduce(
    ranks: &crate::ranks::Ranks,
    choice: AdapterChoice,
    a: &AllreduceArgs,
    args: &BenchArgs,
) -> Result<()> {
    use decisionnce::bench::allreduce::{RN50_PARAMETERS, allreduce};
    let gpu = if a.host_only { None } else { Some(crate::open_gpu(ranks.adapter(choice))?) };
    let floats = a.floats.unwrap_or(RN50_PARAMETERS);
    let bucket = a.bucket_floats.unwrap_or(decisionnce::dist::BUCKET_FLOATS);
    let r = allreduce(ranks.group(), gpu.as_ref(), floats, bucket, args.warmup, args.runs)?;
    if ranks.lead() {
        if let (Some(g), false) = (&gpu, args.json) {
            outln!("adapter: {}", g.adapter_description())?;
        }
        outln!("{}", if args.json { r.to_json() } else { r.to_line() })?;
    }
    Ok(())
}

fn parse_grain(s: &str) -> std::result::Result<ProfileGrain, String> {
    match s.trim().to_ascii_lowercase().as_str() {
        "family" => Ok(ProfileGrain::Family),
        "kernel" => Ok(ProfileGrain::Kernel),
        "shape" => Ok(ProfileGrain::Shape),
        other => Err(format!("'{other}' is not a profile grain: expected family, kernel or shape")),
    }
}

fn print_profile(p: &StepProfile, json: bool) -> Result<()> {
    if json {
        for line in p.to_json_lines() {
            outln!("{line}")?;
        }
        Ok(())
    } else {
        out!("{}", p.to_table())
    }
}

fn print(r: &BenchResult, json: bool) -> Result<()> {
    if json { outln!("{}", r.to_json()) } else { outln!("{}", r.to_line()) }
}

fn shape_args(op: &'static str) -> Error {
    Error::Invalid { op, detail: "give both --channels and --hw, or neither for the RN50 suite".into() }
}

/// What every benchmark runs with: the device, the timing settings, the output format.
struct Bench<'a> {
    gpu: &'a Gpu,
    cfg: BenchConfig,
    json: bool,
    /// The storage precision asked for (only benchmarks that have it accept other than f32).
    precision: Dtype,
}

impl Bench<'_> {
    /// Runs `bench` on each shape of a suite, saying on a terminal which one is compiling,
    /// warming up or timing (the result line that follows clears it).
    fn each<T>(&self, name: &str, shapes: Vec<T>, mut bench: impl FnMut(T) -> Result<()>) -> Result<()> {
        let count = shapes.len();
        for (i, shape) in shapes.into_iter().enumerate() {
            status(&format!("bench {name}: {} of {count}: compiling, warming up, timing", i + 1));
            bench(shape)?;
        }
        Ok(())
    }
}

/// Runs one `bench` subcommand; each is a struct of its flags with a `run` method below.
pub fn run(choice: AdapterChoice, args: BenchArgs) -> Result<()> {
    let precision = args.precision;
    // Why a benchmark takes no --precision but f32; None where it takes f16 too.
    let without_precision = match &args.what {
        What::Conv2d(c) if c.vs_gemm => Some("--vs-gemm compares f32 kernels only"),
        What::Infonce(_) => {
            Some("the objective runs in f32 by design (train --precision f16 hands it f32 embeddings)")
        }
        What::Dispatch(_) | What::Loader(_) | What::Allreduce(_) => Some("it times no kernel arithmetic"),
        _ => None,
    };
    if let (Dtype::F16, Some(why)) = (precision, without_precision) {
        return Err(Error::invalid("bench", format!("--precision {precision} does not apply here: {why}")));
    }
    if let What::Loader(l) = &args.what {
        return bench_loader(l, args.warmup, args.json);
    }
    if let What::Allreduce(a) = &args.what {
        let ranks = crate::ranks::Ranks::start()?;
        let result = bench_allreduce(&ranks, choice, a, &args);
        return ranks.finish(result);
    }
    let gpu = crate::open_gpu(choice)?;
    if precision == Dtype::F16 {
        gpu.require_f16("bench")?;
    }
    let b = Bench {
        gpu: &gpu,
        cfg: BenchConfig { warmup: args.warmup, runs: args.runs, wall_clock: args.wall_clock },
        json: args.json,
        precision,
    };
    if !b.json {
        outln!("adapter: {}", gpu.adapter_description())?;
    }
    match args.what {
        What::Matmul(a) => a.run(&b)?,
        What::Infonce(a) => a.run(&b)?,
        What::Conv2d(a) => a.run(&b)?,
        What::Batchnorm(a) => a.run(&b)?,
        What::Avgpool(a) => a.run(&b)?,
        What::Clip(a) => a.run(&b)?,
        What::Train(a) => a.run(&b)?,
        What::Attention(a) => a.run(&b)?,
        What::Layernorm(a) => a.run(&b)?,
        What::Softmax(a) => a.run(&b)?,
        What::Dispatch(a) => a.run(&b)?,
        What::Loader(_) | What::Allreduce(_) => {}
    }
    Ok(())
}

impl MatmulArgs {
    fn run(self, b: &Bench) -> Result<()> {
        let Self { m, n, k, batch, trans_a, trans_b, kernel } = self;
        let opts = MatmulOptions { trans_a, trans_b };
        let shapes = match (m, n, k) {
            (None, None, None) => kernels::matmul_suite(),
            (Some(m), Some(n), Some(k)) if m > 0 && n > 0 && k > 0 && batch > 0 => {
                vec![kernels::MatmulShape { batch, m, n, k, opts }]
            }
            _ => {
                return Err(Error::Invalid {
                    op: "bench matmul",
                    detail: "give all of --m, --n, --k (each at least 1), or none for the suite".into(),
                });
            }
        };
        b.each("matmul", shapes, |s| print(&kernels::matmul(b.gpu, s, kernel, b.precision, b.cfg)?, b.json))
    }
}

impl InfonceArgs {
    fn run(self, b: &Bench) -> Result<()> {
        let Self { batch, dim, variant, frames } = self;
        status("bench infonce: compiling, warming up, timing");
        print(&objective::infonce(b.gpu, batch, dim, frames, variant, b.cfg)?, b.json)?;
        Ok(())
    }
}

impl Conv2dArgs {
    fn run(self, b: &Bench) -> Result<()> {
        let Self { batch, cin, cout, hw, kernel, stride, pad, backward, variant, vs_gemm, tiny, moments } =
            self;
        let shapes = match (cin, cout, hw, kernel) {
            (None, None, None, None) if tiny => conv::tiny_conv_suite(batch.unwrap_or(128)),
            (None, None, None, None) => conv::conv_suite(batch.unwrap_or(2)),
            (Some(cin), Some(cout), Some(hw), Some(kernel)) => {
                vec![conv::ConvShape { batch: batch.unwrap_or(1), cin, cout, hw, kernel, stride, pad }]
            }
            _ => {
                return Err(Error::Invalid {
                    op: "bench conv2d",
                    detail: "give all of --cin, --cout, --hw, --kernel, or none for the RN50 suite".into(),
                });
            }
        };
        b.each("conv2d", shapes, |s| {
            if moments {
                let (plain, summed) = conv::conv2d_vs_moments(b.gpu, s, variant, b.precision, 3, b.cfg)?;
                print(&plain, b.json)?;
                print(&summed, b.json)?;
                if !b.json {
                    outln!(
                        "  with moments / plain: {:.2}x the time (best median of 3 alternating rounds each)",
                        summed.median_ms / plain.median_ms
                    )?;
                }
            } else if vs_gemm && !backward {
                let (c, g) = conv::conv_vs_gemm(b.gpu, s, variant, 3, b.cfg)?;
                print(&c, b.json)?;
                print(&g, b.json)?;
                if let (false, Some(a), Some(b)) = (b.json, c.gflops(), g.gflops()) {
                    outln!(
                        "  conv2d / equal GEMM: {:.0}% (best median of 3 alternating rounds each)",
                        100.0 * a / b
                    )?;
                }
            } else if backward {
                for r in conv::conv2d_backward(b.gpu, s, variant, b.precision, b.cfg)? {
                    print(&r, b.json)?;
                }
            } else {
                print(&conv::conv2d(b.gpu, s, variant, b.precision, b.cfg)?, b.json)?;
            }
            Ok(())
        })
    }
}

impl BatchnormArgs {
    fn run(self, b: &Bench) -> Result<()> {
        let Self { batch, channels, hw, eval, backward, variant, fused } = self;
        let shapes = match (channels, hw) {
            (None, None) => conv::batchnorm_suite(batch.unwrap_or(2)),
            (Some(channels), Some(hw)) => {
                vec![conv::MapShape { batch: batch.unwrap_or(1), channels, hw }]
            }
            _ => return Err(shape_args("bench batchnorm")),
        };
        b.each("batchnorm", shapes, |s| {
            print(&conv::batchnorm(b.gpu, s, !eval, backward, variant, fused, b.precision, b.cfg)?, b.json)
        })
    }
}

impl AvgpoolArgs {
    fn run(self, b: &Bench) -> Result<()> {
        let Self { batch, channels, hw, kernel, backward } = self;
        let shapes = match (channels, hw) {
            (None, None) => conv::avgpool_suite(batch.unwrap_or(2)),
            (Some(channels), Some(hw)) => {
                vec![(conv::MapShape { batch: batch.unwrap_or(1), channels, hw }, kernel)]
            }
            _ => return Err(shape_args("bench avgpool")),
        };
        b.each("avgpool", shapes, |(s, k)| {
            print(&conv::avgpool(b.gpu, s, k, backward, b.precision, b.cfg)?, b.json)
        })
    }
}

impl ClipArgs {
    fn run(self, b: &Bench) -> Result<()> {
        let Self { model, batch, backward, tower, profile, profile_by } = self;
        let (vision, text) = match tower.as_str() {
            "vision" => (true, false),
            "text" => (false, true),
            "both" => (true, true),
            other => {
                return Err(Error::Invalid {
                    op: "bench clip",
                    detail: format!("unknown tower '{other}': expected vision, text or both"),
                });
            }
        };
        if batch == 0 {
            return Err(Error::Invalid { op: "bench clip", detail: "--batch must be at least 1".into() });
        }
        let run = TowerRun { shape: model, batch, backward, precision: b.precision };
        if vision && profile {
            print_profile(&clip_bench::vision_profile(b.gpu, run, b.cfg, profile_by)?, b.json)?;
        } else if vision {
            status("bench clip: the vision tower: compiling, warming up, timing");
            print(&clip_bench::vision(b.gpu, run, b.cfg)?, b.json)?;
        }
        if text && profile {
            print_profile(&clip_bench::text_profile(b.gpu, run, b.cfg, profile_by)?, b.json)?;
        } else if text {
            status("bench clip: the text tower: compiling, warming up, timing");
            print(&clip_bench::text(b.gpu, run, b.cfg)?, b.json)?;
        }
        Ok(())
    }
}

impl TrainArgs {
    fn run(self, b: &Bench) -> Result<()> {
        let Self { model, batch, micro_batch, frames, loss, baseline, loss_scale, profile, profile_by } =
            self;
        let (variant, baseline) = match loss {
            LossName::Nce(v) => (v, None),
            LossName::Baseline(_) => (Variant::T, baseline.baseline(loss)),
        };
        let batch = batch.unwrap_or(if model.trim().eq_ignore_ascii_case("tiny") { 64 } else { 8 });
        let steps = TrainBenchConfig {
            model,
            batch,
            micro_batch: micro_batch.unwrap_or(batch),
            frames: baseline.map_or(frames, |b| b.kind.frames()),
            variant,
            baseline,
            warmup: b.cfg.warmup,
            steps: b.cfg.runs,
            loss_scale,
            precision: b.precision,
        };
        status(&format!(
            "bench train: {} warm-up and {} timed steps (the first compiles the pipelines)",
            steps.warmup, steps.steps
        ));
        if profile {
            return print_profile(
                &train_bench::profile_train_steps(
                    b.gpu,
                    &steps,
                    ProfileConfig { wall_clock: b.cfg.wall_clock, grain: profile_by },
                )?,
                b.json,
            );
        }
        let r = train_bench::train_steps(b.gpu, &steps)?;
        outln!("{}", if b.json { r.to_json() } else { r.to_line() })?;
        Ok(())
    }
}

impl AttentionArgs {
    fn run(self, b: &Bench) -> Result<()> {
        let Self { batch, heads, len, keys, dim, causal, unfused, compare, backward, kernel, layout } = self;
        let shapes = match (batch, heads, len, dim) {
            (None, None, None, None) if keys.is_none() => attn::attention_suite(),
            _ => {
                let len = len.unwrap_or(77);
                let s = AttentionShape {
                    batch: batch.unwrap_or(64),
                    heads: heads.unwrap_or(8),
                    len,
                    keys: keys.unwrap_or(len),
                    dim: dim.unwrap_or(64),
                    causal,
                };
                if s.batch == 0 || s.heads == 0 || s.len == 0 || s.keys == 0 || s.dim == 0 {
                    return Err(Error::Invalid {
                        op: "bench attention",
                        detail: "--batch, --heads, --len, --keys and --dim must be at least 1".into(),
                    });
                }
                vec![s]
            }
        };
        b.each("attention", shapes, |s| {
            let fused = AttentionImpl::Fused(
                kernel.unwrap_or_else(|| attention::default_kernel(b.gpu, s.len, s.keys, s.dim, s.causal)),
            );
            if compare {
                let f = attn::attention_bench(b.gpu, s, fused, layout, backward, b.precision, b.cfg)?;
                let heads_major = attn::AttentionLayout::HeadsMajor;
                let u = attn::attention_bench(
                    b.gpu,
                    s,
                    AttentionImpl::Unfused,
                    heads_major,
                    backward,
                    b.precision,
                    b.cfg,
                )?;
                print(&f, b.json)?;
                print(&u, b.json)?;
                let speedup = u.median_ms / f.median_ms;
                if b.json {
                    outln!(
                        "{}",
                        serde_json::json!({"kernel": format!("{} vs unfused", f.kernel), "shape": f.shape,
                                "speedup": speedup, "adapter": f.adapter})
                    )?;
                } else {
                    outln!("{:<24} {:<28} fused is {speedup:.2}x faster than unfused", "", f.shape)?;
                }
            } else {
                let imp = if unfused { AttentionImpl::Unfused } else { fused };
                print(&attn::attention_bench(b.gpu, s, imp, layout, backward, b.precision, b.cfg)?, b.json)?;
            }
            Ok(())
        })
    }
}

impl LayernormArgs {
    fn run(self, b: &Bench) -> Result<()> {
        let Self { rows, width, backward } = self;
        let shapes = match (rows, width) {
            (None, None) => vec![(8 * 77, 512), (64 * 77, 512)],
            (Some(r), Some(w)) if r > 0 && w > 0 => vec![(r, w)],
            _ => {
                return Err(Error::Invalid {
                    op: "bench layernorm",
                    detail: "give both --rows and --width (each at least 1), or neither".into(),
                });
            }
        };
        b.each("layernorm", shapes, |(r, w)| {
            print(&attn::layernorm_bench(b.gpu, r, w, backward, b.precision, b.cfg)?, b.json)
        })
    }
}

impl SoftmaxArgs {
    fn run(self, b: &Bench) -> Result<()> {
        let Self { rows, width, causal, backward } = self;
        let shapes = match (rows, width) {
            // Text-tower scores (64 x 8 heads x 77 queries, causal) and the attention pool's
            // (8 x 32 heads x 50 tokens, and 64 x 32 heads of one query over 50 keys).
            (None, None) => vec![(64 * 8 * 77, 77, true), (8 * 32 * 50, 50, false), (64 * 32, 50, false)],
            (Some(r), Some(w)) if r > 0 && w > 0 && (!causal || r % w == 0) => vec![(r, w, causal)],
            _ => {
                return Err(Error::Invalid {
                    op: "bench softmax",
                    detail: "give both --rows and --width (each at least 1, rows a multiple of width \
                                 with --causal), or neither"
                        .into(),
                });
            }
        };
        b.each("softmax", shapes, |(r, w, c)| {
            print(&attn::softmax_bench(b.gpu, r, w, c, backward, b.precision, b.cfg)?, b.json)
        })
    }
}

impl DispatchArgs {
    fn run(self, b: &Bench) -> Result<()> {
        let Self { count } = self;
        let r = kernels::dispatch_overhead(b.gpu, count.max(1))?;
        if b.json {
            outln!("{}", r.to_json())?;
        } else {
            outln!("{}", r.to_lines())?;
        }
        Ok(())
    }
}
