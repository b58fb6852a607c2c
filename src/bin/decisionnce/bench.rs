//! `decisionnce bench`: kernel benchmarks on the chosen adapter.

use clap::{Args, Subcommand};
use decisionnce::bench::attention::{self as attn, AttentionImpl, AttentionShape};
use decisionnce::bench::{BenchConfig, BenchResult, kernels};
use decisionnce::ops::attention::AttentionKernel;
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
    /// Fused multi-head attention (Q, K, V as [batch, heads, len, dim]). With no shape, the text
    /// tower and RN50 attention-pool shapes.
    Attention {
        #[arg(long)]
        batch: Option<usize>,
        #[arg(long)]
        heads: Option<usize>,
        #[arg(long)]
        len: Option<usize>,
        /// Keys per query (default: --len; the attention pool has 1 query over 50 keys).
        #[arg(long)]
        keys: Option<usize>,
        #[arg(long)]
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
        /// Fused kernel family: subgroup or tiled (default: the adapter's choice).
        #[arg(long, value_parser = AttentionKernel::parse)]
        kernel: Option<AttentionKernel>,
    },
    /// Layer norm over the last dimension of [rows, width]. With no shape, the text tower's.
    Layernorm {
        #[arg(long)]
        rows: Option<usize>,
        #[arg(long)]
        width: Option<usize>,
        /// Time forward + backward.
        #[arg(long)]
        backward: bool,
    },
    /// Softmax over the last dimension of [rows, width]. With no shape, the attention scores of
    /// the text tower and the attention pool.
    Softmax {
        #[arg(long)]
        rows: Option<usize>,
        #[arg(long)]
        width: Option<usize>,
        /// Scaled, causally masked scores: rows come in blocks of `width` queries.
        #[arg(long)]
        causal: bool,
        /// Time forward + backward.
        #[arg(long)]
        backward: bool,
    },
    /// Host cost per recorded dispatch; one submit for many dispatches against one each.
    Dispatch {
        #[arg(long, default_value_t = 2000)]
        count: usize,
    },
}

fn print(r: &BenchResult, json: bool) {
    if json {
        println!("{}", r.to_json());
    } else {
        println!("{}", r.to_line());
    }
}

pub fn run(choice: AdapterChoice, args: BenchArgs) -> Result<()> {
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
        What::Attention { batch, heads, len, keys, dim, causal, unfused, compare, backward, kernel } => {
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
            let fused = AttentionImpl::Fused(kernel.unwrap_or_else(|| AttentionKernel::for_gpu(&gpu)));
            for s in shapes {
                if compare {
                    let f = attn::attention_bench(&gpu, s, fused, backward, cfg)?;
                    let u = attn::attention_bench(&gpu, s, AttentionImpl::Unfused, backward, cfg)?;
                    print(&f, args.json);
                    print(&u, args.json);
                    let speedup = u.median_ms / f.median_ms;
                    if args.json {
                        println!(
                            "{}",
                            serde_json::json!({"kernel": format!("{} vs unfused", f.kernel), "shape": f.shape,
                                "speedup": speedup, "adapter": f.adapter})
                        );
                    } else {
                        println!("{:<24} {:<28} fused is {speedup:.2}x faster than unfused", "", f.shape);
                    }
                } else {
                    let imp = if unfused { AttentionImpl::Unfused } else { fused };
                    print(&attn::attention_bench(&gpu, s, imp, backward, cfg)?, args.json);
                }
            }
        }
        What::Layernorm { rows, width, backward } => {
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
            for (r, w) in shapes {
                print(&attn::layernorm_bench(&gpu, r, w, backward, cfg)?, args.json);
            }
        }
        What::Softmax { rows, width, causal, backward } => {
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
            for (r, w, c) in shapes {
                print(&attn::softmax_bench(&gpu, r, w, c, backward, cfg)?, args.json);
            }
        }
        What::Dispatch { count } => {
            let r = kernels::dispatch_overhead(&gpu, count.max(1))?;
            if args.json {
                println!("{}", r.to_json());
            } else {
                println!("{}", r.to_lines());
            }
        }
    }
    Ok(())
}
