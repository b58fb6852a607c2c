#!/usr/bin/env python3
"""How much of the target object's colour a checkpoint's vision features carry.

The synthetic grammar names the target's colour in every instruction, and the colour is the same
in a clip's first and last frame. This script embeds the first and last frame of each clip of a
folder written by `decisionnce synth` (with `decisionnce embed`), and fits a ridge classifier of
the colour (6 classes, chance 16.7%), scored leave one clip out, on three inputs:

  first frame   phi(o_first) / |phi(o_first)|
  last frame    phi(o_last) / |phi(o_last)|
  change        the difference of the two, what DecisionNCE's rewards see

and then splits where the colour sits in what the reward multiplies, the text features
psi(l) / |psi(l)| of the 60 instructions and the clips' changes:

  text    each instruction's colour part, psi(task, colour) less the mean over its task's six
          colours, split over each mirrored pair into the part the twins share (the same colour
          offset in "open the red box" and "close the red box") and the part that flips sign
          between them. A twin's change is the other's reversed (or its opposite motion), so only
          the flipping part can raise the reward of the right colour for both twins: the shared
          part adds to one twin's reward what it takes from the other's.
  change  the share of a task's variance in the clips' changes that lies between its colours
          (the rest is within a colour: scene, distractors, timing).

Usage:
  decisionnce synth --out heldout --videos 120 --frames 16 --size 64 --seed 1000003
  python3 scripts/probe_colour.py --checkpoint runs/x/step-00000600.safetensors --data heldout

With two clips an instruction, as there, the shuffled share is about half and the change's colour
hard to see; a larger set (`--videos 600 --seed 2000003`, ten clips an instruction, about ten
seconds to embed) shows it.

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
            yield (
                frame(row["start_frame"]),
                frame(row["stop_frame"]),
                COLOURS.index(colour[0]),
                task_of(row["narration"]),
            )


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
    phi = embed(args, "image", [x for first, last, _, _ in rows for x in (first, last)])
    first, last = phi[0::2], phi[1::2]
    labels = np.array([c for _, _, c, _ in rows])
    print(f"{len(rows)} clips, colour chance {1 / len(COLOURS):.1%}")
    for name, x in [("first frame", first), ("last frame", last), ("change", last - first)]:
        print(f"  colour from the {name:<12} {leave_one_out(x, labels):6.1%}")
    pairs = mirror_pairs(args.data)
    texts = text_features(args, pairs)
    shared, flipping = colour_parts(texts, pairs)
    total = shared + flipping
    print(f"text: the instructions' colour parts (squared norms, summed over the {len(texts)})")
    print(f"  shared by mirrored twins {shared:8.4f}  ({shared / total:.1%})")
    print(f"  flipping between twins   {flipping:8.4f}  ({flipping / total:.1%})")
    groups = task_groups([t for _, _, _, t in rows])
    change = last - first
    print(
        f"change: share of a task's variance between its colours {between_colours(change, groups, labels):.1%}"
        f" (colours shuffled within the task: {shuffled_between_colours(change, groups, labels):.1%})"
    )


def task_of(instruction):
    """The instruction with its colour word taken out: the task, whatever the object's colour."""
    return " ".join(w for w in instruction.split() if w not in COLOURS)


def mirror_pairs(data):
    path = os.path.join(data, "mirrors.csv")
    with open(path, newline="") as f:
        pairs = [tuple(row) for row in csv.reader(f) if row]
    if not pairs or any(len(p) != 2 for p in pairs):
        sys.exit(f"{path}: expected lines of two mirrored instructions")
    return pairs


def text_features(args, pairs):
    """psi(l) / |psi(l)| of every instruction the mirrored pairs name."""
    texts = sorted({t for pair in pairs for t in pair})
    return dict(zip(texts, embed(args, "text", texts)))


def embed(args, kind, inputs):
    """`decisionnce embed` of `inputs` (kind: image files or texts), each row at unit length."""
    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "features.safetensors")
        cmd = [args.bin, "embed", "--checkpoint", args.checkpoint, "--out", out]
        for x in inputs:
            cmd += [f"--{kind}", x]
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        features = load_file(out)[kind].astype(np.float64)
    return features / np.linalg.norm(features, axis=1, keepdims=True)


def colour_parts(psi, pairs):
    """Squared norms of the instructions' colour parts that mirrored twins share and that flip."""
    by_task = {}
    for text, v in psi.items():
        by_task.setdefault(task_of(text), []).append(v)
    part = {text: v - np.mean(by_task[task_of(text)], axis=0) for text, v in psi.items()}
    shared = flipping = 0.0
    for a, b in pairs:
        # Two twins' parts a and b are (a + b)/2 + (a - b)/2 and (a + b)/2 - (a - b)/2.
        shared += 2 * np.sum(((part[a] + part[b]) / 2) ** 2)
        flipping += 2 * np.sum(((part[a] - part[b]) / 2) ** 2)
    return shared, flipping


def task_groups(tasks):
    """The clips' row indices of each task, in a fixed order (the shuffles draw in it)."""
    return [np.array([i for i, t in enumerate(tasks) if t == task]) for task in sorted(set(tasks))]


def between_colours(change, groups, labels):
    """Share of the changes' variance within each task that lies between the task's colours."""
    between = within = 0.0
    for rows in groups:
        x = change[rows]
        for c in set(labels[rows]):
            mine = x[[j for j, i in enumerate(rows) if labels[i] == c]]
            between += len(mine) * np.sum((mine.mean(0) - x.mean(0)) ** 2)
            within += np.sum((mine - mine.mean(0)) ** 2)
    return between / (between + within)


def shuffled_between_colours(change, groups, labels, draws=200, seed=0):
    """between_colours with the colours shuffled within each task: what the share is by chance
    with this many clips of a colour (with two a colour, about half)."""
    rng = np.random.default_rng(seed)
    shares = []
    for _ in range(draws):
        shuffled = labels.copy()
        for rows in groups:
            shuffled[rows] = rng.permutation(labels[rows])
        shares.append(between_colours(change, groups, shuffled))
    return float(np.mean(shares))


if __name__ == "__main__":
    main()
