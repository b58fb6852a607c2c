#!/usr/bin/env bash
# The real-video check from scratch: scripted Meta-World demonstrations (12 tasks, 4 mirrored
# pairs), 240 training clips and 120 held-out ones of other task variations, then the tiny model
# trained from random weights on them for 1600 steps and scored on the held-out clips, as the
# README's table.
#
#   bash scripts/metaworld_run.sh DIR [train flags...]
#
# DIR gets the videos of both splits with train.csv, heldout.csv and mirrors.csv (made once,
# reused when present), venv/ (mujoco, metaworld and pillow from PyPI, made once) and run/ (the
# training run; give --out to put it elsewhere). Extra flags go to `decisionnce train`; one of the run's size flags below replaces
# its default: e.g. `--loss clip` for the CLIP-loss baseline, `--seed 1`, `--steps 800` (the run of
# the README's earlier rows).
set -euo pipefail
if [ $# -lt 1 ]; then
    sed -n 2,13p "$0" | sed 's/^# \{0,1\}//'
    exit 2
fi
dir="$1"
shift
repo="$(cd "$(dirname "$0")/.." && pwd)"
mkdir -p "$dir"
if [ ! -x "$dir/venv/bin/python" ]; then
    python3 -m venv "$dir/venv"
    "$dir/venv/bin/pip" install --quiet --disable-pip-version-check mujoco metaworld pillow packaging
fi
make_split() {
    local name=$1 episodes=$2 seed=$3
    if [ ! -f "$dir/$name.csv" ]; then
        "$dir/venv/bin/python" "$repo/scripts/make_metaworld_videos.py" --out "$dir" --split "$name" \
            --episodes "$episodes" --seed "$seed"
    fi
}
make_split train 20 0
make_split heldout 10 1
[ -x "$repo/target/release/decisionnce" ] || (cd "$repo" && cargo build --release)
# The run's size; a flag given on the command line replaces its default here.
defaults=()
for pair in "--model=tiny" "--batch-size=12" "--steps=1600" "--warmup=20" "--out=$dir/run"; do
    flag=${pair%%=*}
    case " $* " in *" $flag "*|*" $flag="*) ;; *) defaults+=("$flag" "${pair#*=}") ;; esac
done
"$repo/target/release/decisionnce" train \
    --data-root "$dir" --annotations "$dir/train.csv" \
    --eval-annotations "$dir/heldout.csv" --eval-mirrors "$dir/mirrors.csv" \
    "${defaults[@]}" "$@"
