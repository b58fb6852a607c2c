#!/usr/bin/env python3
"""The zero-shot reward of a video for instructions, plotted: DecisionNCE's reward
r_t = cos(phi(o_t+1), psi(l)) - cos(phi(o_t), psi(l)) of each frame step, and the similarity
cos(phi(o_t), psi(l)) it is the change of, for one or more instructions over a folder of frames.

    pip install ./python matplotlib
    python3 examples/reward_curve.py --model DecisionNCE-T --frames FOLDER \\
        --text "open the drawer" --text "close the drawer" --out reward.png

--model is a released model's name (looked up in ~/.cache/DecisionNCE or $DECISIONNCE_CACHE) or a
checkpoint path. The frames are the folder's .png / .jpg files sorted by name (or a pattern with
* and ?). Without --out the table is printed only (matplotlib is needed for the plot alone).
"""

import argparse

import decisionnce


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", required=True, help="DecisionNCE-P, DecisionNCE-T or a checkpoint path")
    ap.add_argument("--frames", required=True, help="a folder of frames, or a pattern with * and ?")
    ap.add_argument("--text", action="append", required=True, help="an instruction (repeatable)")
    ap.add_argument("--device", default=None, help="auto, gpu or software")
    ap.add_argument("--out", help="the plot to write (PNG, SVG or PDF)")
    ap.add_argument("--title", help="the plot's title")
    args = ap.parse_args(argv)

    model = decisionnce.load(args.model, device=args.device)
    curves = {text: model.reward_curve(args.frames, text) for text in args.text}
    print("step\t" + "\t".join(args.text))
    steps = len(next(iter(curves.values())))
    for t in range(steps):
        print(f"{t}\t" + "\t".join(f"{c.rewards[t]:.6f}" for c in curves.values()))
    print("total\t" + "\t".join(f"{c.total:.6f}" for c in curves.values()))
    if args.out:
        plot(curves, args.out, args.title or args.frames)


def plot(curves, out, title):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (top, bottom) = plt.subplots(2, 1, figsize=(7, 5.5), sharex=True)
    width = 0.8 / len(curves)
    for i, (text, c) in enumerate(curves.items()):
        frames = range(len(c.similarity))
        (line,) = top.plot(frames, c.similarity, marker="o", ms=3, label=f"{text} (total {c.total:+.3f})")
        between = [t + 0.5 + (i - (len(curves) - 1) / 2) * width for t in range(len(c))]
        bottom.bar(between, c.rewards, width=width, color=line.get_color(), alpha=0.8)
    top.set_ylabel("cos(phi(o_t), psi(l))")
    top.set_title(title)
    top.legend(fontsize=8)
    bottom.axhline(0, color="black", lw=0.6)
    bottom.set_ylabel("reward r_t")
    bottom.set_xlabel("frame t (rewards between t and t+1)")
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
