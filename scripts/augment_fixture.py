"""Reference crops for tests/data.rs: torchvision's resized_crop (bilinear, antialias=True) after
ColorJitter-style brightness on a float tensor, for a fixed synthetic image.

Run from the repository root: python3 scripts/augment_fixture.py
Writes tests/fixtures/augment_torchvision.json.
"""

import json

import torch
import torchvision.transforms.functional as F
from torchvision.transforms import InterpolationMode

W, H = 37, 29


def pixel(x, y):
    # Must match `fixture_image` in tests/data.rs.
    return [(x * 7 + y * 3) % 256, (x * x + 5 * y) % 256, (11 * x * y + 40) % 256]


def main():
    img = torch.tensor([[pixel(x, y) for x in range(W)] for y in range(H)], dtype=torch.float64)
    img = img.permute(2, 0, 1) / 255.0  # [3, H, W], as ToTensor gives
    cases = []
    # (x, y, w, h, brightness, res): downscale, upscale, mixed, whole image, thin crops.
    for x, y, w, h, b, res in [
        (3, 2, 30, 24, 1.0, 8),
        (0, 0, 37, 29, 0.7, 12),
        (10, 5, 6, 5, 1.3, 12),
        (1, 4, 25, 9, 1.5, 8),
        (20, 0, 17, 29, 0.5, 5),
        (0, 10, 37, 3, 1.1, 7),
    ]:
        j = F.adjust_brightness(img, b)
        out = F.resized_crop(j.float(), y, x, h, w, [res, res], InterpolationMode.BILINEAR, antialias=True)
        cases.append({"x": x, "y": y, "w": w, "h": h, "brightness": b, "res": res,
                      "values": [round(v, 6) for v in out.flatten().tolist()]})
    with open("tests/fixtures/augment_torchvision.json", "w") as f:
        json.dump({"width": W, "height": H, "cases": cases}, f)
        f.write("\n")


if __name__ == "__main__":
    main()
