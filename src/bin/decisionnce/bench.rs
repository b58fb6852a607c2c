//! `decisionnce bench`: kernel benchmarks on the chosen adapter.

use clap::{Args, Subcommand};
use decisionnce::bench::{BenchConfig, BenchResult, kernels, objective};
use decisionnce::decisionnce::Variant;
use decisionnce::ops::{MatmulKernel, MatmulOptions};
use decisionnce::{AdapterChoice, Error, Result};

#[derive(Args)]
pub struct BenchArgs {
    #[command(subcommand)]
    what: What,
    /// One JSON object per line instead of a table.
    #[arg(long, global = true)]
    json: bool,
    /// Timed runs per benchmark (the median is reported).
    #[arg(long, global = true, default_value_t = 7)]
    runs: usize,
    /// Untimed runs first (pipeline compilation, caches).
    #[arg(long, global = true, default_value_t = 2)]
    warmup: usize,
    /// Time with the host clock (record + submit + wait) even when GPU timestamps exist.
    #[arg(long, global = true)]
    wall_clock: bool,
}

#[derive(Subcommand)]
enum What {
    /// C = op(A) op(B). With no shape, the suite of squares and transformer shapes.
    Matmul {
        #[arg(long)]
        m: Option<usize>,
        #[arg(long)]
        n: Option<usize>,
        #[arg(long)]
        k: Option<usize>,
        /// Independent matrices in the batch.
        #[arg(long, default_value_t = 1)]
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
    },
    /// The DecisionNCE loss, forward and backward (GFLOP/s counts the similarity matmuls).
    Infonce {
        #[arg(long, default_value_t = 1024)]
        batch: usize,
        #[arg(long, default_value_t = 1024)]
        dim: usize,
        /// p, t or clip.
        #[arg(long, default_value = "t", value_parser = Variant::parse)]
        variant: Variant,
        /// Frames per segment.
        #[arg(long, default_value_t = 2)]
        frames: usize,
    },
    /// Host cost per recorded dispatch; one submit for many dispatches against one each.
    Dispatch {
        #[arg(long, default_value_t = 2000)]
        count: usize,
    },
    /// Data loader: segments/s and frames/s of JPEG decode + augment (no GPU).
    Loader(LoaderArgs),
}

#[derive(Args)]
struct LoaderArgs {
    #[arg(long)]
    data_root: std::path::PathBuf,
    #[arg(long)]
    annotations: std::path::PathBuf,
    /// Loader threads (default: 1, then every core).
    #[arg(long)]
    threads: Option<usize>,
    #[arg(long, default_value_t = 32)]
    batch_size: usize,
    /// Batches timed per thread count.
    #[arg(long, default_value_t = 12)]
    batches: usize,
    #[arg(long, default_value_t = 2)]
    frames: usize,
    #[arg(long, default_value_t = 224)]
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
        println!("{}", data.name());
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
        println!("{}", if json { r.to_json() } else { r.to_line() });
    }
    Ok(())
}

fn print(r: &BenchResult, json: bool) {
    if json {
        println!("{}", r.to_json());
    } else {
        println!("{}", r.to_line());
    }
}

pub fn run(choice: AdapterChoice, args: BenchArgs) -> Result<()> {
    if let What::Loader(l) = &args.what {
        return bench_loader(l, args.warmup, args.json);
    }
    let gpu = crate::open_gpu(choice)?;
    let cfg = BenchConfig { warmup: args.warmup, runs: args.runs, wall_clock: args.wall_clock };
    if !args.json {
        println!("adapter: {}", gpu.adapter_description());
    }
    match args.what {
        What::Matmul { m, n, k, batch, trans_a, trans_b, kernel } => {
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
            for s in shapes {
                print(&kernels::matmul(&gpu, s, kernel, cfg)?, args.json);
            }
        }
        What::Infonce { batch, dim, variant, frames } => {
            print(&objective::infonce(&gpu, batch, dim, frames, variant, cfg)?, args.json);
        }
        What::Dispatch { count } => {
            let r = kernels::dispatch_overhead(&gpu, count.max(1))?;
            if args.json {
                println!("{}", r.to_json());
            } else {
                println!("{}", r.to_lines());
            }
        }
        What::Loader(_) => {}
    }
    Ok(())
}
