#!/usr/bin/env python3
"""How much of the target object's colour a checkpoint's vision features carry.

The synthetic grammar names the target's colour in every instruction, and the colour is the same
in a clip's first and last frame. This script embeds the first and last frame of each clip of a
folder written by `decisionnce synth` (with `decisionnce embed`), and fits a ridge classifier of
the colour (6 classes, chance 16.7%), scored leave one clip out, on three inputs:

  first frame   phi(o_first) / |phi(o_first)|
  last frame    phi(o_last) / |phi(o_last)|
  change        the difference of the two, what DecisionNCE's rewards see

Usage:
  decisionnce synth --out heldout --videos 120 --frames 16 --size 64 --seed 1000003
  python3 scripts/probe_colour.py --checkpoint runs/x/step-00000600.safetensors --data heldout

Needs numpy and safetensors (pip install numpy safetensors); `--bin` names the decisionnce
binary (default: target/release/decisionnce, else `decisionnce` on PATH).
"""

import argparse
import csv
import os
import shutil
import subprocess
import sys
import tempfile

import numpy as np
from safetensors.numpy import load_file

COLOURS = ["red", "green", "blue", "yellow", "purple", "orange"]


def default_bin():
    local = os.path.join(os.path.dirname(__file__), "..", "target", "release", "decisionnce")
    return local if os.path.exists(local) else (shutil.which("decisionnce") or "decisionnce")


def clips(data):
    with open(os.path.join(data, "annotations.csv"), newline="") as f:
        for row in csv.DictReader(f):
            words = row["narration"].split()
            colour = [c for c in COLOURS if c in words]
            if len(colour) != 1:
                sys.exit(f"{row['narration']!r} names no single colour of the synthetic grammar")
            frame = lambda n: os.path.join(data, row["video_id"], f"frame_{int(n):010d}.jpg")
            yield frame(row["start_frame"]), frame(row["stop_frame"]), COLOURS.index(colour[0])


def leave_one_out(features, labels, ridge=1.0):
    """Share of rows whose colour a ridge classifier fitted on the other rows gets right."""
    # Each dimension centred and scaled first: an untrained tower's features all point nearly the
    # same way, and only their small differences can carry the colour.
    features = (features - features.mean(0)) / (features.std(0) + 1e-12)
    targets = np.eye(len(COLOURS))[labels]
    right = 0
    for i in range(len(labels)):
        keep = np.arange(len(labels)) != i
        a = features[keep]
        w = np.linalg.solve(a.T @ a + ridge * np.eye(a.shape[1]), a.T @ targets[keep])
        right += int((features[i] @ w).argmax() == labels[i])
    return right / len(labels)


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--data", required=True, help="a folder written by `decisionnce synth`")
    p.add_argument("--bin", default=default_bin())
    args = p.parse_args()
    rows = list(clips(args.data))
    if len(rows) < 2 * len(COLOURS):
        sys.exit(f"{len(rows)} clips are too few to probe {len(COLOURS)} colours")
    images = [x for first, last, _ in rows for x in (first, last)]
    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "features.safetensors")
        cmd = [args.bin, "embed", "--checkpoint", args.checkpoint, "--out", out]
        for image in images:
            cmd += ["--image", image]
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        phi = load_file(out)["image"].astype(np.float64)
    phi /= np.linalg.norm(phi, axis=1, keepdims=True)
    first, last = phi[0::2], phi[1::2]
    labels = np.array([c for _, _, c in rows])
    print(f"{len(rows)} clips, colour chance {1 / len(COLOURS):.1%}")
    for name, x in [("first frame", first), ("last frame", last), ("change", last - first)]:
        print(f"  colour from the {name:<12} {leave_one_out(x, labels):6.1%}")


if __name__ == "__main__":
    main()
