#!/usr/bin/env python3
"""Golden fixtures for the DecisionNCE objective: tests/fixtures/objective_*.safetensors.

Each file holds fixed random features (float32) and PyTorch's loss, reward matrix and gradients
for one variant, computed in float64 from those same float32 values, plus PyTorch's own float32
error on each (max |float32 result - float64 result|), which the Rust test turns into its
tolerance. The reward is written the way the official training code structures it (one
similarity matrix per frame or transition, then summed), which is deliberately not how the
engine computes it, so the two are independent.

    python3 scripts/make_objective_fixtures.py            # writes tests/fixtures/

Needs torch and safetensors; the Rust tests never run it.
"""

import pathlib

import torch
import torch.nn.functional as F
from safetensors.torch import save_file

B, D = 8, 16
OUT = pathlib.Path(__file__).resolve().parent.parent / "tests" / "fixtures"

# (file stem, variant, frames, logit scale, how strongly the frames drift towards the text: from
# far-off to nearly aligned batches, so both saturated and soft softmaxes are covered)
CASES = [
    ("objective_p_f2", "p", 2, 100.0, 0.3),
    ("objective_p_f4", "p", 4, 100.0, 1.0),
    ("objective_t_f2", "t", 2, 100.0, 0.3),
    ("objective_t_f4", "t", 4, 100.0, 0.6),
    ("objective_clip_f2", "clip", 2, 100.0, 0.6),
    ("objective_t_f3_scale10", "t", 3, 10.0, 0.3),
]


def unit(x, eps=0.0):
    return x / (x.norm(dim=-1, keepdim=True) + eps)


def reward_matrix(variant, visual, text, scale):
    """visual [B, F, D], text [B, D] -> [B, B]."""
    t = unit(text)
    frames = visual.transpose(0, 1)  # [F, B, D]
    if variant == "p":
        per_frame = unit(frames) @ t.T  # [F, B, B]
        half = frames.shape[0] // 2
        return scale * (per_frame[half:] - per_frame[:half]).sum(0)
    if variant == "t":
        steps = unit(frames[1:] - frames[:-1], eps=1e-6)  # [F-1, B, D]
        return (scale * (steps @ t.T)).sum(0)
    if variant == "clip":
        return scale * unit(frames[-1]) @ t.T
    raise ValueError(variant)


def evaluate(variant, visual, text, scale):
    visual = visual.clone().requires_grad_(True)
    text = text.clone().requires_grad_(True)
    reward = reward_matrix(variant, visual, text, scale)
    labels = torch.arange(reward.shape[0])
    loss = (F.cross_entropy(reward, labels) + F.cross_entropy(reward.T, labels)) / 2
    loss.backward()
    return {
        "loss": loss.detach().reshape(1),
        "reward": reward.detach(),
        "grad_visual": visual.grad,
        "grad_text": text.grad,
    }


def main():
    OUT.mkdir(parents=True, exist_ok=True)
    for i, (stem, variant, frames, scale, drift) in enumerate(CASES):
        g = torch.Generator().manual_seed(1000 + i)
        text = torch.randn(B, D, generator=g)
        visual = torch.randn(B, frames, D, generator=g)
        visual += drift * torch.linspace(0.0, 1.0, frames)[None, :, None] * text[:, None, :]
        visual, text = visual.float(), text.float()
        want = evaluate(variant, visual.double(), text.double(), scale)
        single = evaluate(variant, visual, text, scale)
        tensors = {"visual": visual.contiguous(), "text": text.contiguous()}
        for name, value in want.items():
            tensors[name] = value.contiguous()
            err = (single[name].double() - value).abs().max()
            tensors[f"{name}_f32_error"] = err.reshape(1)
        meta = {"variant": variant, "frames": str(frames), "logit_scale": repr(scale)}
        save_file(tensors, str(OUT / f"{stem}.safetensors"), metadata=meta)
        errs = ", ".join(f"{k} {tensors[k + '_f32_error'].item():.2e}" for k in want)
        print(f"{stem}: loss {want['loss'].item():.6f}; float32 error: {errs}")


if __name__ == "__main__":
    main()
