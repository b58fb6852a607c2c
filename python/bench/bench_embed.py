#!/usr/bin/env python3
"""Images per second through the Python package against the CLI, on the same batch.

Writes N PNG frames, then alternates, --runs times each, two whole processes doing the same
work: `decisionnce embed --checkpoint C --image f_1 ... --image f_N --out X` and a Python process
that imports decisionnce, loads C and calls `encode_image([f_1, ..., f_N])`. Each is timed from
start to exit (decoding, preprocessing, pipeline compilation and the encoder included in both;
the CLI also writes its output, Python also starts its interpreter and imports numpy). Prints
the medians and the fastest runs (on a shared machine the fastest is the least disturbed),
images/s and Python's overhead by each, then Python's steady-state rate in one process
(pipelines compiled, the same call repeated) and, for the array path, the same frames as one
uint8 [N, H, W, 3] array.

    python3 python/bench/bench_embed.py [--checkpoint C] [--images 1024] [--size 64] [--runs 5]

Needs the package installed (pip install ./python) and the CLI built (cargo build --release;
--cli or $DECISIONNCE_BIN to point elsewhere).
"""

import argparse
import json
import os
import pathlib
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np

REPO = pathlib.Path(__file__).resolve().parents[2]

PY_RUN = """
import sys, decisionnce
frames = sys.argv[3:]
model = decisionnce.load(sys.argv[1], device=sys.argv[2])
feats = model.encode_image(frames, batch_size=32)
assert feats.shape[0] == len(frames)
"""


def timed(cmd):
    t0 = time.perf_counter()
    done = subprocess.run(cmd, capture_output=True, text=True)
    if done.returncode != 0:
        sys.exit(f"{cmd[0]} failed: {done.stderr}")
    return time.perf_counter() - t0


def main():
    target = pathlib.Path(os.environ.get("CARGO_TARGET_DIR", REPO / "target"))
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", default=str(REPO / "tests/fixtures/clip_model/tiny.safetensors"))
    ap.add_argument("--images", type=int, default=1024)
    ap.add_argument("--size", type=int, default=64, help="frame width and height")
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--device", default=os.environ.get("DECISIONNCE_ADAPTER", "auto"))
    ap.add_argument("--cli", default=os.environ.get("DECISIONNCE_BIN", str(target / "release" / "decisionnce")))
    ap.add_argument("--json", action="store_true", help="one JSON object instead of the table")
    args = ap.parse_args()

    from PIL import Image

    import decisionnce

    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = pathlib.Path(tmp)
        frames = rng.integers(0, 256, size=(args.images, args.size, args.size, 3), dtype=np.uint8)
        paths = []
        for i, f in enumerate(frames):
            p = tmp / f"frame_{i:05}.png"
            Image.fromarray(f).save(p)
            paths.append(str(p))
        cli = [args.cli, "--adapter", args.device, "embed", "--checkpoint", args.checkpoint, "--batch-size", "32"]
        cli += [a for p in paths for a in ("--image", p)] + ["--out", str(tmp / "out.safetensors")]
        py = [sys.executable, "-c", PY_RUN, args.checkpoint, args.device, *paths]
        times = {"cli": [], "python": []}
        for _ in range(args.runs):
            times["cli"].append(timed(cli))
            times["python"].append(timed(py))
        model = decisionnce.load(args.checkpoint, device=args.device)
        model.encode_image(paths[:32])
        steady, steady_array = [], []
        for _ in range(args.runs):
            t0 = time.perf_counter()
            model.encode_image(paths)
            steady.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            model.encode_image(frames)
            steady_array.append(time.perf_counter() - t0)

    n = args.images
    cli_s, py_s = statistics.median(times["cli"]), statistics.median(times["python"])
    result = {
        "adapter": model.device,
        "checkpoint": args.checkpoint,
        "model": model.name,
        "images": n,
        "size": args.size,
        "runs": args.runs,
        "cli_s": times["cli"],
        "python_s": times["python"],
        "cli_images_per_s": n / cli_s,
        "python_images_per_s": n / py_s,
        "python_overhead": py_s / cli_s - 1,
        "python_overhead_fastest": min(times["python"]) / min(times["cli"]) - 1,
        "steady_files_images_per_s": n / statistics.median(steady),
        "steady_array_images_per_s": n / statistics.median(steady_array),
    }
    if args.json:
        print(json.dumps(result))
        return
    print(f"adapter: {result['adapter']}")
    print(f"{n} PNG frames of {args.size}x{args.size}, {model.name} from {args.checkpoint}, batch 32, {args.runs} runs each")
    print(f"  CLI embed (whole process)        median {cli_s:7.2f} s  {n / cli_s:8.1f} images/s  runs {fmt(times['cli'])}")
    print(f"  Python encode_image (process)    median {py_s:7.2f} s  {n / py_s:8.1f} images/s  runs {fmt(times['python'])}")
    print(f"  fastest runs                     CLI {min(times['cli']):.2f} s, Python {min(times['python']):.2f} s")
    print(
        f"  Python overhead                  {100 * result['python_overhead']:+.1f}% (medians), "
        f"{100 * result['python_overhead_fastest']:+.1f}% (fastest runs)"
    )
    print(f"  Python steady state, files       {result['steady_files_images_per_s']:8.1f} images/s")
    print(f"  Python steady state, uint8 array {result['steady_array_images_per_s']:8.1f} images/s")


def fmt(xs):
    return " ".join(f"{x:.2f}" for x in xs)


if __name__ == "__main__":
    main()
