#!/usr/bin/env python3
"""Writes tests/fixtures/clip_model/: a small random CLIP-format model and what PyTorch computes
with it, for tests/engine/clip_model.rs (which reads it with no Python).

The model is open_clip's CLIP with CLIP's own architecture (quick_gelu=True): a ModifiedResNet of
width 4, layers (2, 1, 1, 1) on 64 px images (so layer1 has a block without downsample and the
attention pool a 2x2 grid plus the mean token, 2 heads), and a text transformer of width 64 (one
head, as CLIP's width / 64 rule infers), 2 layers, context 77 and a vocabulary of 256 (the tests
feed ids below 256; the start and end tokens are 254 and 255 so the end is still the argmax).
Every BatchNorm has random affine parameters and running statistics near the statistics of a
calibration batch, every bias and LayerNorm is random, so no branch is invisible. All values are
rounded to float16 precision, so the float16 copy in the nested file is the same model.

- tiny.safetensors: the state dict (CLIP's key names, f32; num_batches_tracked as i64).
- tiny.pth: torch.save of the state dict (f32).
- tiny_nested.pth: DecisionNCE's release layout {'model': {'model.' + k: v}}, floats as f16.
- expected.safetensors: inputs `pixels` [2,3,64,64] and `ids` [2,77] (f32 holding integers);
  outputs computed in float64 and stored as f32: `image_eval`, `image_train`, `text`;
  the running statistics after the train-mode forward (`after.<bn key>`); and the gradients
  `grad.<param>` of loss = sum(image_train * w_image) + sum(text * w_text) with the weights
  `w_image`, `w_text`. The header metadata `f32_error` is a JSON map from each output name to
  max |float32 PyTorch - float64 PyTorch|, PyTorch's own float32 error on that output.

Run from the repository root: python3 scripts/make_clip_model_fixtures.py
Needs: torch, safetensors, open_clip_torch (pip install open_clip_torch).
"""
import copy
import json
import math
import os

import torch
from safetensors.torch import save_file

from open_clip.model import CLIP, CLIPTextCfg, CLIPVisionCfg

OUT = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "tests", "fixtures",
                   "clip_model")
VOCAB = 256
CONTEXT = 77
GRAD_PARAMS = [
    "visual.conv1.weight",
    "visual.layer1.0.bn1.weight",
    "visual.layer1.1.conv2.weight",
    "visual.layer4.0.downsample.0.weight",
    "visual.layer4.0.bn3.bias",
    "visual.attnpool.positional_embedding",
    "visual.attnpool.q_proj.weight",
    "visual.attnpool.v_proj.bias",
    "visual.attnpool.c_proj.weight",
    "transformer.resblocks.0.attn.in_proj_weight",
    "transformer.resblocks.1.attn.in_proj_bias",
    "transformer.resblocks.0.ln_1.weight",
    "transformer.resblocks.1.mlp.c_fc.weight",
    "token_embedding.weight",
    "positional_embedding",
    "ln_final.bias",
    "text_projection",
]
AFTER = [
    "visual.bn1.running_mean",
    "visual.bn1.running_var",
    "visual.layer1.1.bn2.running_mean",
    "visual.layer4.0.downsample.1.running_var",
]


def f16_exact(t):
    return t.half().float() if t.is_floating_point() else t


def build():
    torch.manual_seed(0)
    model = CLIP(
        embed_dim=32,
        vision_cfg=CLIPVisionCfg(layers=(2, 1, 1, 1), width=4, image_size=64),
        text_cfg=CLIPTextCfg(context_length=CONTEXT, vocab_size=VOCAB, width=64, heads=1, layers=2),
        quick_gelu=True,
    )
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for name, p in model.named_parameters():
            if name.endswith(".bias") or name.endswith("in_proj_bias"):
                p.copy_(torch.randn(p.shape, generator=g) * 0.1)
            elif ".bn" in name or ".downsample.1." in name or "ln_" in name:  # norm weights
                p.copy_(torch.rand(p.shape, generator=g) + 0.5)
            elif name in ("positional_embedding", "visual.attnpool.positional_embedding"):
                p.copy_(torch.randn(p.shape, generator=g) * 0.1)
        # Running statistics near those of a calibration batch, then moved, so eval and train
        # mode normalise differently and both stay in a sane range.
        for m in model.visual.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.momentum = 1.0
        model.visual.train()
        model.visual(torch.randn(4, 3, 64, 64, generator=g))
        for m in model.visual.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.momentum = 0.1
                m.running_mean.add_(torch.randn(m.running_mean.shape, generator=g) * 0.1)
                m.running_var.mul_(torch.rand(m.running_var.shape, generator=g) * 0.4 + 0.8)
                m.num_batches_tracked.fill_(int(torch.randint(1, 1000, (1,), generator=g)))
        for p in list(model.parameters()) + list(model.buffers()):
            p.copy_(f16_exact(p))
    return model


def inputs():
    g = torch.Generator().manual_seed(2)
    pixels = f16_exact(torch.randn(2, 3, 64, 64, generator=g))
    ids = torch.zeros(2, CONTEXT, dtype=torch.long)
    for row, length in enumerate([5, 20]):
        ids[row, 0] = VOCAB - 2
        ids[row, 1:1 + length] = torch.randint(1, VOCAB - 2, (length,), generator=g)
        ids[row, 1 + length] = VOCAB - 1
    w_image = f16_exact(torch.randn(2, 32, generator=g))
    w_text = f16_exact(torch.randn(2, 32, generator=g))
    return pixels, ids, w_image, w_text


def run(model, pixels, ids, w_image, w_text):
    """Eval-mode image features, then one train-mode forward with gradients."""
    dtype = next(model.parameters()).dtype
    pixels, w_image, w_text = pixels.to(dtype), w_image.to(dtype), w_text.to(dtype)
    model.eval()
    with torch.no_grad():
        image_eval = model.encode_image(pixels)
    model.train()
    model.zero_grad()
    image_train = model.encode_image(pixels)
    text = model.encode_text(ids)
    loss = (image_train * w_image).sum() + (text * w_text).sum()
    loss.backward()
    params = dict(model.named_parameters())
    buffers = dict(model.named_buffers())
    out = {"image_eval": image_eval, "image_train": image_train.detach(), "text": text.detach()}
    for k in AFTER:
        out["after." + k] = buffers[k].clone()
    for k in GRAD_PARAMS:
        out["grad." + k] = params[k].grad.clone()
    return out


def main():
    os.makedirs(OUT, exist_ok=True)
    model = build()
    sd = {k: v.clone() for k, v in model.state_dict().items()}
    pixels, ids, w_image, w_text = inputs()

    got32 = run(copy.deepcopy(model), pixels, ids, w_image, w_text)
    got64 = run(copy.deepcopy(model).double(), pixels, ids, w_image, w_text)
    errors = {k: (got32[k].double() - got64[k]).abs().max().item() for k in got32}
    scales = {k: got64[k].abs().max().item() for k in got64}

    save_file({k: v.contiguous() for k, v in sd.items()}, os.path.join(OUT, "tiny.safetensors"),
              metadata={"format": "pt"})
    torch.save(sd, os.path.join(OUT, "tiny.pth"))
    torch.save({"model": {"model." + k: (v.half() if v.is_floating_point() else v) for k, v in sd.items()}},
               os.path.join(OUT, "tiny_nested.pth"))

    tensors = {"pixels": pixels, "ids": ids.float(), "w_image": w_image, "w_text": w_text}
    tensors.update({k: v.float().contiguous() for k, v in got64.items()})
    save_file(tensors, os.path.join(OUT, "expected.safetensors"),
              metadata={"f32_error": json.dumps(errors), "scale": json.dumps(scales)})
    for k in sorted(errors):
        print(f"{k:55s} max|x| {scales[k]:10.4g}  f32 err {errors[k]:.3g}")
    total = sum(os.path.getsize(os.path.join(OUT, f)) for f in os.listdir(OUT))
    print(f"{total / 1e6:.2f} MB in {OUT}")


if __name__ == "__main__":
    main()
