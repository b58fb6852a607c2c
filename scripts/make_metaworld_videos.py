#!/usr/bin/env python3
"""Real robot-arm video for training and evaluating from scratch: scripted Meta-World demonstrations.

Renders episodes of Meta-World's simulated Sawyer arm (MuJoCo physics, rendered off-screen) doing
twelve tasks from one fixed camera, each driven by Meta-World's own scripted policy with Gaussian
action noise, and writes them in the EPIC-KITCHENS layout that `decisionnce train --data-root`,
`eval` and `data` read, one split at a time into one frames root (so a training run's held-out
clips, `train --eval-annotations`, sit under the same `--data-root`):

    OUT/MW_<split>_<task>_<episode>/frame_0000000001.jpg ...
    OUT/<split>.csv         one clip per episode, its instruction in `narration`
    OUT/mirrors.csv         the mirrored pairs (open/close the door, ...), for --mirror-pairs and
                            eval --mirrors

Four of the twelve tasks come in mirrored pairs that start where the other ends (open/close the
door, the drawer, the window, the faucet), so single frames cannot tell the twins apart and only
the direction of change can. Object positions vary per episode (Meta-World's task variations),
and so does the policy's noise; episodes that do not reach their goal are dropped and redrawn.

Needs `pip install mujoco metaworld pillow` (PyPI) and an off-screen OpenGL: on a machine without
a GPU, Mesa's EGL (Debian: libegl1 libegl-mesa0, usually present) with MUJOCO_GL=egl, the default
here, or OSMesa (libosmesa6) with MUJOCO_GL=osmesa.

    python scripts/make_metaworld_videos.py --out /data/mw --split train --episodes 20 --seed 0
    python scripts/make_metaworld_videos.py --out /data/mw --split heldout --episodes 10 --seed 1
"""

import argparse
import csv
import os
import sys
import time

os.environ.setdefault("MUJOCO_GL", "egl")

# (Meta-World environment, scripted policy class, instruction, mirrored twin's environment or None)
TASKS = [
    ("door-open-v3", "SawyerDoorOpenV3Policy", "open the door", "door-close-v3"),
    ("door-close-v3", "SawyerDoorCloseV3Policy", "close the door", "door-open-v3"),
    ("drawer-open-v3", "SawyerDrawerOpenV3Policy", "open the drawer", "drawer-close-v3"),
    ("drawer-close-v3", "SawyerDrawerCloseV3Policy", "close the drawer", "drawer-open-v3"),
    ("window-open-v3", "SawyerWindowOpenV3Policy", "open the window", "window-close-v3"),
    ("window-close-v3", "SawyerWindowCloseV3Policy", "close the window", "window-open-v3"),
    ("faucet-open-v3", "SawyerFaucetOpenV3Policy", "turn the faucet on", "faucet-close-v3"),
    ("faucet-close-v3", "SawyerFaucetCloseV3Policy", "turn the faucet off", "faucet-open-v3"),
    ("button-press-topdown-v3", "SawyerButtonPressTopdownV3Policy", "press the button", None),
    ("push-v3", "SawyerPushV3Policy", "push the puck to the target", None),
    ("lever-pull-v3", "SawyerLeverPullV3Policy", "pull the lever up", None),
    ("plate-slide-v3", "SawyerPlateSlideV3Policy", "slide the plate into the goal", None),
]

HEADER = [
    "narration_id", "participant_id", "video_id", "narration_timestamp", "start_timestamp",
    "stop_timestamp", "start_frame", "stop_frame", "narration", "verb", "verb_class", "noun",
    "noun_class", "all_nouns", "all_noun_classes",
]


def timestamp(seconds):
    h, rem = divmod(seconds, 3600)
    m, s = divmod(rem, 60)
    return f"{int(h):02d}:{int(m):02d}:{s:05.2f}"


class Camera:
    """Off-screen renders of one named camera at a small size. Shadows and reflections are off and
    multisampling is 0: on a software OpenGL they cost 15x the frame (0.25 s against 15 ms at
    96 px) and change little at this size."""

    def __init__(self, env, name, size):
        import mujoco

        self.mujoco, self.env, self.name = mujoco, env.unwrapped, name
        self.env.model.vis.quality.offsamples = 0
        self.renderer = mujoco.Renderer(self.env.model, size, size)

    def __call__(self):
        flags = self.mujoco.mjtRndFlag
        self.renderer.update_scene(self.env.data, camera=self.name)
        self.renderer.scene.flags[flags.mjRND_SHADOW] = False
        self.renderer.scene.flags[flags.mjRND_REFLECTION] = False
        # Meta-World's corner camera looks at the table upside down: flip it upright.
        return self.renderer.render()[::-1].copy()


def episode(env, render, policy, rng, args):
    """One noisy scripted episode: the rendered frames up to success and a few after, or None."""
    import numpy as np

    obs, _ = env.reset(seed=int(rng.integers(2**31)))
    frames = [render()]
    done_at = None
    for step in range(args.max_steps):
        action = policy.get_action(obs)
        action = np.clip(action + rng.normal(0.0, args.noise, size=action.shape), -1.0, 1.0)
        obs, _, _, truncated, info = env.step(action)
        if step % args.every == args.every - 1:
            frames.append(render())
        if done_at is None and info.get("success", 0.0) > 0.5:
            done_at = step
        if done_at is not None and step >= done_at + args.settle:
            break
        if truncated:
            break
    if done_at is None:
        return None
    frames.append(render())
    return frames


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", required=True, help="frames root to write into (made when absent)")
    p.add_argument("--split", default="train", help="name of the split: its CSV and video ids (default train)")
    p.add_argument("--episodes", type=int, default=20, help="episodes per task (default 20)")
    p.add_argument("--seed", type=int, default=0, help="seed of the task variations and the noise")
    p.add_argument("--size", type=int, default=96, help="frame side in pixels (default 96)")
    p.add_argument("--every", type=int, default=4, help="simulation steps per frame (default 4)")
    p.add_argument("--noise", type=float, default=0.1, help="action noise std (default 0.1)")
    p.add_argument("--settle", type=int, default=8, help="steps kept after success (default 8)")
    p.add_argument("--max-steps", type=int, default=500, help="steps before giving up an episode")
    p.add_argument("--camera", default="corner", help="Meta-World camera name (default corner)")
    args = p.parse_args()
    if args.episodes < 1 or args.size < 16 or args.every < 1:
        sys.exit("--episodes must be >= 1, --size >= 16, --every >= 1")
    if not args.split.isidentifier():
        sys.exit(f"--split must be a plain name (letters, digits, _), got {args.split!r}")
    csv_path = os.path.join(args.out, f"{args.split}.csv")
    if os.path.exists(csv_path):
        sys.exit(f"{csv_path} exists: split {args.split!r} was written already")

    import gymnasium as gym
    import metaworld  # noqa: F401 (registers the Meta-World environments)
    import numpy as np
    from metaworld import policies
    from PIL import Image

    os.makedirs(args.out, exist_ok=True)
    rng = np.random.default_rng(args.seed)
    rows = []
    started = time.time()
    for t, (name, policy_name, text, _) in enumerate(TASKS):
        env = gym.make("Meta-World/MT1", env_name=name, disable_env_checker=True)
        render = Camera(env, args.camera, args.size)
        policy = getattr(policies, policy_name)()
        kept, tries = 0, 0
        while kept < args.episodes:
            tries += 1
            if tries > 5 * args.episodes:
                sys.exit(f"{name}: only {kept} of {tries} episodes reached the goal; raise --max-steps or lower --noise")
            frames = episode(env, render, policy, rng, args)
            if frames is None:
                continue
            video = f"MW_{args.split}_{t:02d}_{kept:04d}"
            # A folder left by an interrupted run of this split is written over.
            os.makedirs(os.path.join(args.out, video), exist_ok=True)
            for i, f in enumerate(frames):
                Image.fromarray(f).save(
                    os.path.join(args.out, video, f"frame_{i + 1:010d}.jpg"), quality=92
                )
            seconds = len(frames) / 30.0
            verb, noun = text.split(" ")[0], name.rsplit("-", 2)[0]
            rows.append([
                f"{video}_0", "MW", video, timestamp(0), timestamp(0), timestamp(seconds), 1,
                len(frames), text, verb, t, noun, t, f"['{noun}']", f"[{t}]",
            ])
            kept += 1
        render.renderer.close()
        env.close()
        print(f"{name}: {kept} episodes ({tries - kept} redrawn), {time.time() - started:.0f} s so far", flush=True)
    with open(csv_path + ".tmp", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(HEADER)
        w.writerows(rows)
    # The CSV last, renamed into place: its presence means the split is complete.
    os.replace(csv_path + ".tmp", csv_path)
    texts = {name: text for name, _, text, _ in TASKS}
    with open(os.path.join(args.out, "mirrors.csv"), "w", newline="") as f:
        w = csv.writer(f)
        for name, _, text, twin in TASKS:
            if twin is not None and name < twin:
                w.writerow([text, texts[twin]])
    print(f"wrote {len(rows)} clips of {len(TASKS)} tasks to {csv_path} in {time.time() - started:.0f} s")


if __name__ == "__main__":
    main()
