#!/usr/bin/env python3
"""Times the training step `decisionnce bench train` times, in PyTorch with open_clip on the CPU,
as the reference for the engine's speed (README, "Measured"). Never needed by the tests.

The step, as src/bench/train.rs and src/train/run.rs run it:
- the model: open_clip's CLIP with quick_gelu=True and the engine's configuration
  (src/clip/config.rs): `tiny` is a ModifiedResNet of width 8, layers 1-1-1-1 at 64 px with an
  attention pool of 4 heads, a text transformer of width 64, 1 head, 2 layers over CLIP's
  vocabulary of 49408 and 77 positions, embedding 64; `rn50` is OpenAI's RN50 at 224 px;
  random weights (open_clip's initialisation; the cost does not depend on the values);
- the batch: B segments of F frames of uniform random pixels in [-1.5, 1.5), two batches used
  alternately, with the instructions of the synthetic grammar (src/data/synthetic.rs, segment i
  gets instruction i mod 60) tokenised by CLIP's tokenizer;
- the text tower computes only the first `longest instruction + 1` positions, as the engine does
  (the causal mask makes the rest irrelevant, the features are the same); `--full-context` runs
  open_clip's `encode_text` over all 77 instead;
- BatchNorm in train mode; the step as the engine runs it (src/train/gradcache.rs): with
  micro-batch = batch (the default, as `bench train`'s) one forward and one backward of the whole
  batch with the DecisionNCE-T loss (logit scale 100, the transitions normalised with + 1e-6);
  with smaller micro-batches the gradient cache: every micro-batch embedded with autograd off,
  the loss on the whole batch and its gradient with respect to the embeddings, then each
  micro-batch embedded again with autograd on and back-propagated from its slice of those
  gradients. `--grad-cache` runs the cache even with one micro-batch (two forwards, what the
  engine did before it took the direct path). PyTorch's BatchNorm updates its running statistics
  in both forwards of the cache, the engine's in the first only (negligible work);
- Adam (betas 0.9 / 0.999, eps 1e-6, lr 1e-5) with the official L2 weight decay of 1e-3 on
  weights of rank >= 2 not named `.bias`; `logit_scale` not trained; gradients cleared after.

The loss is read back every step (`.item()`), as the engine's step ends with its loss readback.
Prints the median ms per step over `--runs` after `--warmup` steps, samples (segments) and frames
per second, and the threads PyTorch used (`torch.get_num_threads()`, by default the machine's
cores); `--json` prints one JSON object instead.

`--profile` runs the `--runs` steps under torch.profiler instead and prints where PyTorch's step
goes in the engine's kernel families (`bench train --profile`'s rows): each ATen operator's self
CPU time per step, summed into conv2d (the forward), conv2d-backward (the data and weight
gradients together: PyTorch computes both in one operator, the engine's conv2d-data and
conv2d-weight rows), batchnorm, matmul, attention, pool, layernorm, softmax, embedding, optim
(Adam's whole step), elementwise and other (allocation, views), with the operators of each; `--json` gives one object per
family (`family`, `ms`, `share`, `ops`). Profiling slows the step a little; the family shares are
what it is for.

Run from anywhere: python3 scripts/bench_pytorch_step.py --model tiny --batch 64
Needs: torch, open_clip_torch.
"""
import argparse
import json
import os
import statistics
import time

import torch
import torch.nn.functional as F

import open_clip
from open_clip.model import CLIP, CLIPTextCfg, CLIPVisionCfg
from open_clip.transformer import text_global_pool

LR, BETAS, EPS, WEIGHT_DECAY, LOGIT_SCALE, TRANSITION_EPS = 1e-5, (0.9, 0.999), 1e-6, 1e-3, 100.0, 1e-6

# src/clip/config.rs: (embed_dim, vision layers, vision width, image size, text width, heads, layers)
CONFIGS = {
    "tiny": (64, (1, 1, 1, 1), 8, 64, 64, 1, 2),
    "rn50": (1024, (3, 4, 6, 3), 64, 224, 512, 8, 12),
    "rn101": (512, (3, 4, 23, 3), 64, 224, 512, 8, 12),
}

# src/data/synthetic.rs: Task::all() in its order (first of the mirrored pair, then the other;
# families in FAMILIES order; colours in COLOURS order).
COLOURS = ["red", "green", "blue", "yellow", "purple", "orange"]
TEMPLATES = [
    ["move the {} block left", "push the {} block away", "open the {} box", "turn on the {} lamp", "lift the {} ball"],
    ["move the {} block right", "pull the {} block closer", "close the {} box", "turn off the {} lamp",
     "put down the {} ball"],
]
INSTRUCTIONS = [t.format(c) for pair in TEMPLATES for t in pair for c in COLOURS]


def build(name):
    embed, layers, width, size, t_width, t_heads, t_layers = CONFIGS[name]
    return CLIP(
        embed_dim=embed,
        vision_cfg=CLIPVisionCfg(layers=layers, width=width, image_size=size),
        text_cfg=CLIPTextCfg(context_length=77, vocab_size=49408, width=t_width, heads=t_heads, layers=t_layers),
        quick_gelu=True,
    )


def encode_text(model, ids, full_context):
    if full_context:
        return model.encode_text(ids)
    # As the engine: only the positions up to the batch's last end token (the largest id).
    length = int(ids.argmax(dim=-1).max()) + 1
    ids = ids[:, :length]
    x = model.token_embedding(ids) + model.positional_embedding[:length]
    x = model.transformer(x, attn_mask=model.attn_mask[:length, :length])
    x = model.ln_final(x)
    x = text_global_pool(x, ids, model.text_pool_type)
    return x @ model.text_projection


def unit(x, eps=0.0):
    return x / (x.norm(dim=-1, keepdim=True) + eps)


def decisionnce_t(visual, text):
    steps = unit(visual[:, 1:] - visual[:, :-1], eps=TRANSITION_EPS)  # [B, F-1, D]
    reward = LOGIT_SCALE * torch.einsum("bkd,cd->bc", steps, unit(text))
    labels = torch.arange(reward.shape[0])
    return (F.cross_entropy(reward, labels) + F.cross_entropy(reward.T, labels)) / 2


# ATen operators by the engine's kernel family (src/gpu/family.rs names); anything unlisted that
# does arithmetic on tensors is elementwise, the bookkeeping ops (views, allocation) "other".
FAMILIES = {
    "conv2d": ["aten::mkldnn_convolution", "aten::convolution", "aten::_convolution", "aten::conv2d"],
    "conv2d-backward": ["aten::convolution_backward"],
    "batchnorm": ["aten::native_batch_norm", "aten::native_batch_norm_backward", "aten::batch_norm",
                  "aten::_batch_norm_impl_index", "aten::_batch_norm_impl_index_backward"],
    "matmul": ["aten::mm", "aten::addmm", "aten::bmm", "aten::matmul", "aten::linear", "aten::einsum"],
    "attention": ["aten::_scaled_dot_product_flash_attention_for_cpu",
                  "aten::_scaled_dot_product_flash_attention_for_cpu_backward",
                  "aten::scaled_dot_product_attention"],
    "pool": ["aten::avg_pool2d", "aten::avg_pool2d_backward", "aten::adaptive_avg_pool2d"],
    "layernorm": ["aten::native_layer_norm", "aten::native_layer_norm_backward", "aten::layer_norm"],
    "softmax": ["aten::_softmax", "aten::_softmax_backward_data", "aten::_log_softmax",
                "aten::_log_softmax_backward_data"],
    "embedding": ["aten::embedding", "aten::embedding_dense_backward", "aten::embedding_backward"],
    "other": ["aten::empty", "aten::empty_strided", "aten::view", "aten::as_strided", "aten::as_strided_",
              "aten::reshape", "aten::transpose", "aten::permute", "aten::t", "aten::expand", "aten::slice",
              "aten::select", "aten::unsqueeze", "aten::squeeze", "aten::detach", "aten::detach_",
              "aten::alias", "aten::resize_", "aten::_unsafe_view", "aten::result_type", "aten::item",
              "aten::_local_scalar_dense", "aten::lift_fresh", "aten::set_"],
}


def family_of(name):
    if name.startswith("Optimizer.step") or name.startswith("Optimizer.zero_grad"):
        return "optim"
    for family, ops in FAMILIES.items():
        if name in ops:
            return family
    if name.startswith("aten::"):
        return "elementwise"
    return None  # profiler ranges (autograd nodes, optimizer sub-ranges): counted by their own ops


def profile_steps(step, batches, runs):
    """Self CPU ms per step by family, with each family's operators, over `runs` profiled steps."""
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for i in range(runs):
            step(batches[i % 2])
    events = prof.key_averages()
    # Adam's step is timed whole: its per-tensor (foreach) arithmetic would otherwise count as
    # elementwise, so that part moves to optim.
    inside_optim = {}
    for e in prof.events():
        if e.name.startswith("Optimizer.step") or e.name.startswith("Optimizer.zero_grad"):
            inside_optim.update((id(c), c) for c in _descendants(e))
    families = {}
    for e in events:
        family = family_of(e.key)
        if family is None:
            continue
        ms = e.self_cpu_time_total / 1e3 / runs
        entry = families.setdefault(family, {"ms": 0.0, "ops": {}})
        entry["ms"] += ms
        entry["ops"][e.key] = entry["ops"].get(e.key, 0.0) + ms
    optim = families.setdefault("optim", {"ms": 0.0, "ops": {}})
    for e in inside_optim.values():
        if family_of(e.name) != "elementwise" or "elementwise" not in families:
            continue
        ms = e.self_cpu_time_total / 1e3 / runs
        elementwise = families["elementwise"]
        elementwise["ms"] -= ms
        elementwise["ops"][e.name] -= ms
        optim["ms"] += ms
        optim["ops"][e.name] = optim["ops"].get(e.name, 0.0) + ms
    return families


def _descendants(event):
    stack, out = list(event.cpu_children), []
    while stack:
        e = stack.pop()
        out.append(e)
        stack.extend(e.cpu_children)
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", default="tiny", choices=sorted(CONFIGS))
    ap.add_argument("--batch", type=int, help="segments per step (default: 64 for tiny, 8 otherwise)")
    ap.add_argument("--micro-batch", type=int, help="segments per forward (default: the whole batch)")
    ap.add_argument("--frames", type=int, default=2)
    ap.add_argument("--runs", type=int, default=7)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--threads", type=int, help="torch.set_num_threads (default: PyTorch's, the cores)")
    ap.add_argument("--grad-cache", action="store_true",
                    help="the gradient cache even with one micro-batch (two forwards and one backward)")
    ap.add_argument("--full-context", action="store_true", help="the text tower over all 77 positions")
    ap.add_argument("--profile", action="store_true",
                    help="the --runs steps under torch.profiler: self CPU ms per step by the engine's kernel families")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    batch = args.batch or (64 if args.model == "tiny" else 8)
    micro = args.micro_batch or batch
    frames = args.frames
    if batch < 1 or micro < 1 or frames < 2 or args.runs < 1 or args.warmup < 0:
        ap.error("batch, micro-batch and runs must be at least 1, frames at least 2, warmup at least 0")
    if args.threads:
        torch.set_num_threads(args.threads)

    torch.manual_seed(0)
    model = build(args.model)
    model.train()
    size = CONFIGS[args.model][3]
    named = [(n, p) for n, p in model.named_parameters() if n != "logit_scale"]
    decay = [p for n, p in named if p.ndim >= 2 and not n.endswith(".bias")]
    rest = [p for n, p in named if not (p.ndim >= 2 and not n.endswith(".bias"))]
    opt = torch.optim.Adam([{"params": decay, "weight_decay": WEIGHT_DECAY}, {"params": rest, "weight_decay": 0.0}],
                           lr=LR, betas=BETAS, eps=EPS)
    tokenizer = open_clip.get_tokenizer("RN50")
    ids = tokenizer([INSTRUCTIONS[i % len(INSTRUCTIONS)] for i in range(batch)])
    g = torch.Generator().manual_seed(1)
    batches = [torch.rand(batch, frames, 3, size, size, generator=g) * 3.0 - 1.5 for _ in range(2)]
    parts = [range(s, min(s + micro, batch)) for s in range(0, batch, micro)]

    def embed(pixels, rows):
        px = pixels[rows.start:rows.stop]
        m = px.shape[0]
        visual = model.encode_image(px.reshape(m * frames, 3, size, size)).reshape(m, frames, -1)
        return visual, encode_text(model, ids[rows.start:rows.stop], args.full_context)

    cached_step = args.grad_cache or len(parts) > 1

    def step(pixels):
        if not cached_step:
            visual, text = embed(pixels, range(0, batch))
            loss = decisionnce_t(visual, text)
            loss.backward()
        else:
            with torch.no_grad():
                cached = [embed(pixels, rows) for rows in parts]
            visual = torch.cat([v for v, _ in cached]).requires_grad_()
            text = torch.cat([t for _, t in cached]).requires_grad_()
            loss = decisionnce_t(visual, text)
            loss.backward()
            for rows in parts:
                v, t = embed(pixels, rows)
                torch.autograd.backward([v, t], [visual.grad[rows.start:rows.stop], text.grad[rows.start:rows.stop]])
        opt.step()
        opt.zero_grad()
        return loss.item()

    if args.profile:
        for i in range(args.warmup):
            step(batches[i % 2])
        families = profile_steps(step, batches, args.runs)
        total = sum(f["ms"] for f in families.values())
        rows = sorted(families.items(), key=lambda kv: -kv[1]["ms"])
        if args.json:
            for name, f in rows:
                print(json.dumps({"family": name, "ms": f["ms"], "share": f["ms"] / total if total else 0.0,
                                  "ops": f["ops"], "model": args.model, "batch": batch,
                                  "threads": torch.get_num_threads(), "torch": torch.__version__}))
        else:
            print(f"pytorch_train_step {args.model} b{batch} micro{micro} f{frames} t profile: "
                  f"{total:.1f} ms of operator self time per step over {args.runs} steps, "
                  f"{torch.get_num_threads()} threads; torch {torch.__version__}")
            print(f"{'family':<16} {'ms':>9} {'% step':>7}  operators (ms)")
            for name, f in rows:
                ops = ", ".join(f"{k.removeprefix('aten::')} {v:.1f}"
                                for k, v in sorted(f["ops"].items(), key=lambda kv: -kv[1])[:4] if v >= 0.05)
                print(f"{name:<16} {f['ms']:9.2f} {100 * f['ms'] / total:6.1f}%  {ops}")
        return

    times = []
    for i in range(args.warmup + args.runs):
        start = time.perf_counter()
        step(batches[i % 2])
        if i >= args.warmup:
            times.append((time.perf_counter() - start) * 1e3)
    ms = statistics.median(times)
    result = {
        "kernel": "pytorch_train_step",
        "shape": f"{args.model} b{batch} micro{micro} f{frames} t",
        "median_ms": ms,
        "min_ms": min(times),
        "runs": args.runs,
        "times_ms": times,
        "steps_per_s": 1e3 / ms,
        "samples_per_s": batch * 1e3 / ms,
        "frames_per_s": batch * frames * 1e3 / ms,
        "threads": torch.get_num_threads(),
        "cpus": os.cpu_count(),
        "grad_cache": cached_step,
        "text_positions": "77" if args.full_context else "up to the longest instruction",
        "torch": torch.__version__,
        "open_clip": open_clip.__version__,
    }
    if args.json:
        print(json.dumps(result))
    else:
        print(f"pytorch_train_step {result['shape']}: median {ms:.1f} ms (min {min(times):.1f}) over {args.runs} steps, "
              f"{result['steps_per_s']:.3f} steps/s, {result['samples_per_s']:.1f} samples/s, "
              f"{result['frames_per_s']:.1f} frames/s; {result['threads']} threads on {os.cpu_count()} CPUs; "
              f"gradient cache {'on' if result['grad_cache'] else 'off'}; torch {torch.__version__}, "
              f"open_clip {open_clip.__version__}")


if __name__ == "__main__":
    main()
