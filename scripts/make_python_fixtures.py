#!/usr/bin/env python3
"""Writes tests/fixtures/python/array_rule.safetensors: the official DecisionNCE package's
preprocessing of image tensors, computed by torchvision, as the reference for the Python
package's array rule (python/tests/test_preprocess.py reads it with numpy only).

The official `encode_image` given a tensor divides it by 255 when its largest value is above 10,
then applies T.Resize(R, interpolation=BICUBIC, antialias=None), T.CenterCrop(R) and
T.Normalize(CLIP mean, CLIP std). Cases, each an input and its output at R = 24:

- u8_down: uint8 frames [2, 27, 40, 3] (channels last, as robot code holds them), given to the
  official code as the float tensor [2, 3, 27, 40] of the same values: divided by 255, shrunk.
- f32_up: float values in [0, 1] [1, 3, 15, 20]: not divided (max <= 10), enlarged; the bicubic
  overshoot past [0, 1] is kept (no clamping on float tensors).
- f32_255: float values in [0, 255] [1, 3, 30, 26]: divided, shrunk to 27 x 24 and cropped.

Run from the repository root: python3 scripts/make_python_fixtures.py
Needs: torch, torchvision, safetensors, numpy.
"""
import os

import numpy as np
import torch
import torchvision.transforms as T
from safetensors.torch import save_file
from torchvision.transforms import InterpolationMode

R = 24
OUT = os.path.join(os.path.dirname(__file__), "..", "tests", "fixtures", "python")
MEAN = (0.48145466, 0.4578275, 0.40821073)
STD = (0.26862954, 0.26130258, 0.27577711)


def official(x: torch.Tensor) -> torch.Tensor:
    """The official package's tensor branch of encode_image, before the encoder."""
    if torch.max(x) > 10.0:
        x = x / 255.0
    return torch.nn.Sequential(
        T.Resize(R, interpolation=InterpolationMode.BICUBIC, antialias=None),
        T.CenterCrop(R),
        T.Normalize(MEAN, STD),
    )(x)


def main():
    rng = np.random.default_rng(16)
    h, w = 27, 40
    yy, xx = np.mgrid[0:h, 0:w]
    base = np.stack([xx * 255 / (w - 1), yy * 255 / (h - 1), (xx + yy) * 255 / (w + h - 2)], -1)
    frames = np.stack([base, base[::-1]])
    frames = np.clip(frames + rng.integers(-50, 51, size=frames.shape), 0, 255).astype(np.uint8)
    frames[:, 6:10, 12:22] = [255, 0, 0]  # a hard edge, for ringing
    unit = rng.random((1, 3, 15, 20), dtype=np.float32)
    levels = (rng.random((1, 3, 30, 26)) * 255).astype(np.float32)
    out = {
        "u8_down_input": torch.from_numpy(frames),
        "u8_down": official(torch.from_numpy(frames).permute(0, 3, 1, 2).float()),
        "f32_up_input": torch.from_numpy(unit),
        "f32_up": official(torch.from_numpy(unit)),
        "f32_255_input": torch.from_numpy(levels),
        "f32_255": official(torch.from_numpy(levels)),
    }
    os.makedirs(OUT, exist_ok=True)
    save_file(
        {k: v.contiguous() for k, v in out.items()},
        os.path.join(OUT, "array_rule.safetensors"),
        metadata={"resolution": str(R), "torch": torch.__version__},
    )


if __name__ == "__main__":
    main()
