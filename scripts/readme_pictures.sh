#!/bin/sh
# Regenerates the pictures in docs/pictures/ and the evaluation table shown in the README: the
# default synthetic run (`cargo run --release -- train`), with the held-out clips also scored every
# 25 steps for eval.png (scoring leaves the training itself unchanged: same losses, same model).
# Two to five minutes on the software adapter. Usage: scripts/readme_pictures.sh (from the root).
set -eu
out=$(mktemp -d)
trap 'rm -rf "$out"' EXIT
cargo run --release -- train --out "$out/run" --eval-every 25
mkdir -p docs/pictures
cp "$out/run/loss.png" "$out/run/eval.png" docs/pictures/
for name in reward_curves total_reward_heatmap correlation_histogram; do
    cp "$out/run/eval/$name.png" docs/pictures/
done
ls -l docs/pictures
