#!/usr/bin/env python3
"""Writes tests/fixtures/train_steps.safetensors: ten whole DecisionNCE-T training steps of the
tiny CLIP in tests/fixtures/clip_model/tiny.safetensors, as PyTorch and open_clip run them, for
tests/engine/train_steps.rs (which reads it with no Python). Like llm.c's test_gpt2, the Rust test
repeats the same steps and must reproduce every loss and the final weights.

One step, as `decisionnce train` runs it:
- BatchNorm in train mode, its statistics per micro-batch (the batch of B = 4 segments of F = 2
  frames goes through the encoders as two micro-batches of 2, as gradient caching does; the
  running statistics are updated once per micro-batch);
- the DecisionNCE-T loss on the whole batch: per segment the unit transition phi(o_2) - phi(o_1)
  (normalised with + 1e-6 as the official code does) against the unit instruction embedding,
  scaled by a fixed logit scale of 20, symmetric cross-entropy over the batch;
- backward, then Adam (betas 0.9 / 0.999, eps 1e-6) at a constant lr with the official run's L2
  weight decay of 1e-3 on weights of rank >= 2 that are not biases; `logit_scale` is not trained.

The same steps run in float64 (the reference stored) and in float32 (to measure PyTorch's own
float32 error, stored in the metadata as `f32_error`, a JSON map from each stored output to
max |float32 - float64|, which the Rust test turns into its tolerance).

Stored: `pixels` [B, F, 3, 64, 64], `ids` [B, 77] (f32 holding integers), `loss` [10] (float64
losses as f32), and `final.<name>` for a set of parameters and running statistics after step 10.

Run from the repository root: python3 scripts/make_train_step_fixtures.py
Needs: torch, safetensors, open_clip_torch.
"""
import copy
import json
import os

import torch
import torch.nn.functional as F
from safetensors.torch import load_file, save_file

from open_clip.model import CLIP, CLIPTextCfg, CLIPVisionCfg

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
MODEL = os.path.join(ROOT, "tests", "fixtures", "clip_model", "tiny.safetensors")
OUT = os.path.join(ROOT, "tests", "fixtures", "train_steps.safetensors")
VOCAB, CONTEXT = 256, 77
B, FRAMES, MICRO = 4, 2, 2
STEPS, LR, WEIGHT_DECAY, EPS, LOGIT_SCALE = 10, 1e-4, 1e-3, 1e-6, 20.0
FINAL = [
    "visual.conv1.weight",
    "visual.bn1.weight",
    "visual.bn1.running_mean",
    "visual.bn1.running_var",
    "visual.layer1.1.conv2.weight",
    "visual.layer4.0.downsample.0.weight",
    "visual.layer4.0.bn3.bias",
    "visual.attnpool.positional_embedding",
    "visual.attnpool.c_proj.weight",
    "visual.attnpool.c_proj.bias",
    "transformer.resblocks.0.attn.in_proj_weight",
    "transformer.resblocks.1.mlp.c_fc.weight",
    "transformer.resblocks.1.ln_2.bias",
    "token_embedding.weight",
    "positional_embedding",
    "ln_final.weight",
    "text_projection",
]


def build():
    model = CLIP(
        embed_dim=32,
        vision_cfg=CLIPVisionCfg(layers=(2, 1, 1, 1), width=4, image_size=64),
        text_cfg=CLIPTextCfg(context_length=CONTEXT, vocab_size=VOCAB, width=64, heads=1, layers=2),
        quick_gelu=True,
    )
    model.load_state_dict(load_file(MODEL))
    return model


def inputs(seed):
    g = torch.Generator().manual_seed(seed)
    # Segments whose second frame moves away from the first, so transitions are not tiny.
    first = torch.randn(B, 1, 3, 64, 64, generator=g)
    pixels = torch.cat([first, first + 0.5 * torch.randn(B, 1, 3, 64, 64, generator=g)], dim=1)
    pixels = pixels.half().float()
    ids = torch.zeros(B, CONTEXT, dtype=torch.long)
    for row, length in enumerate([3, 9, 14, 6]):
        ids[row, 0] = VOCAB - 2
        ids[row, 1:1 + length] = torch.randint(1, VOCAB - 2, (length,), generator=g)
        ids[row, 1 + length] = VOCAB - 1
    return pixels, ids


def unit(x, eps=0.0):
    return x / (x.norm(dim=-1, keepdim=True) + eps)


def decisionnce_t(visual, text):
    steps = unit(visual[:, 1:] - visual[:, :-1], eps=1e-6)  # [B, F-1, D]
    reward = (LOGIT_SCALE * torch.einsum("bkd,cd->kbc", steps, unit(text))).sum(0)
    labels = torch.arange(reward.shape[0])
    return (F.cross_entropy(reward, labels) + F.cross_entropy(reward.T, labels)) / 2


def train(model, pixels, ids):
    dtype = next(model.parameters()).dtype
    pixels = pixels.to(dtype)
    model.train()
    named = [(n, p) for n, p in model.named_parameters() if n != "logit_scale"]
    decay = [p for n, p in named if p.ndim >= 2 and not n.endswith(".bias")]
    rest = [p for n, p in named if not (p.ndim >= 2 and not n.endswith(".bias"))]
    opt = torch.optim.Adam([{"params": decay, "weight_decay": WEIGHT_DECAY}, {"params": rest, "weight_decay": 0.0}],
                           lr=LR, betas=(0.9, 0.999), eps=EPS, foreach=False)
    losses = []
    for _ in range(STEPS):
        opt.zero_grad()
        visual, text = [], []
        for start in range(0, B, MICRO):
            px = pixels[start:start + MICRO]
            m = px.shape[0]
            visual.append(model.encode_image(px.reshape(m * FRAMES, 3, 64, 64)).reshape(m, FRAMES, -1))
            text.append(model.encode_text(ids[start:start + MICRO]))
        loss = decisionnce_t(torch.cat(visual), torch.cat(text))
        loss.backward()
        opt.step()
        losses.append(loss.item())
    state = dict(model.state_dict())
    out = {"loss": torch.tensor(losses, dtype=torch.float64)}
    for k in FINAL:
        out["final." + k] = state[k].detach().clone().double()
    return out


def main():
    model = build()
    pixels, ids = inputs(7)
    got32 = train(copy.deepcopy(model), pixels, ids)
    got64 = train(copy.deepcopy(model).double(), pixels, ids)
    errors = {k: (got32[k].double() - got64[k]).abs().max().item() for k in got32}
    tensors = {"pixels": pixels.contiguous(), "ids": ids.float()}
    tensors.update({k: v.float().contiguous() for k, v in got64.items()})
    meta = {"f32_error": json.dumps(errors), "lr": repr(LR), "weight_decay": repr(WEIGHT_DECAY),
            "eps": repr(EPS), "logit_scale": repr(LOGIT_SCALE), "steps": str(STEPS),
            "micro_batch": str(MICRO)}
    save_file(tensors, OUT, metadata=meta)
    print("losses (float64):", " ".join(f"{x:.6f}" for x in got64["loss"].tolist()))
    for k in sorted(errors):
        print(f"{k:55s} max|x| {got64[k].abs().max().item():10.4g}  f32 err {errors[k]:.3g}")
    print(f"wrote {OUT} ({os.path.getsize(OUT) / 1e3:.0f} kB)")


if __name__ == "__main__":
    main()
