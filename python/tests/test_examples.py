"""examples/reward_curve.py prints the curves Model.reward_curve computes."""

import subprocess
import sys

import numpy as np
from PIL import Image

from conftest import DEVICE, REPO


def test_reward_curve_example_prints_the_curves(tmp_path, full_vocab, model):
    rng = np.random.default_rng(8)
    for t in range(3):
        Image.fromarray(rng.integers(0, 256, size=(40, 50, 3), dtype=np.uint8)).save(tmp_path / f"{t}.png")
    texts = ["open the drawer", "close the drawer"]
    cmd = [sys.executable, REPO / "examples" / "reward_curve.py", "--model", full_vocab, "--frames", tmp_path]
    cmd += ["--device", DEVICE] + [a for t in texts for a in ("--text", t)]
    done = subprocess.run([str(c) for c in cmd], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    rows = [line.split("\t") for line in done.stdout.strip().splitlines()]
    assert rows[0] == ["step"] + texts and [r[0] for r in rows[1:]] == ["0", "1", "total"]
    for j, text in enumerate(texts):
        curve = model.reward_curve(tmp_path, text)
        assert [r[j + 1] for r in rows[1:3]] == [f"{x:.6f}" for x in curve.rewards]
        assert rows[3][j + 1] == f"{curve.total:.6f}"
