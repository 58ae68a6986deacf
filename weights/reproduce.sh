#!/usr/bin/env bash
# Rebuilds weights/tiny.safetensors the way it was made: film action-free walks in training
# worlds, label them with `lelan label`, pre-train tiny() without J_col, fine-tune with J_col
# (10, then 20), add walks among obstacles, drive the J_col-20 policy through training worlds
# and label the frames it visits (on-policy walks), fine-tune on all; drive that policy
# through other training worlds, label, and fine-tune once more with the swerving teachers
# drawn a quarter of the time; drive that one through a third set of worlds, label, and
# fine-tune with J_clear (the predicted path kept clear of the labeled obstacle points);
# drive that one through a fourth set, label, fine-tune; fine-tune once more with relational
# prompts made from each frame's labels; evaluate on held-out worlds. About 4 hours on a
# 2-core CPU (2026-12-20/22: 3 + 12 + 11 + 6 + 7.5 min filming and driving, 9 + 7 + 6 + 6 +
# 7 + 5.5 min labeling, 33 + 3 + 4 × 19 + 14 + 22 + 24 min training, the last two beside
# another training run). The datasets with something in the way keep their labels' obstacle points
# (weights/label/keep_obstacles.toml); steps before the last do not use them.
# Usage: weights/reproduce.sh [WORK]
set -euo pipefail
cd "$(dirname "$0")/.."
WORK=${1:-runs/default}
mkdir -p "$WORK/walks"
cargo build --release -p lelan
L=target/release/lelan
scenes=(office entrance_hall home outside)
# 717 walks of 60 frames (seeds 0–719), in three datasets labeled apart (each holds out its
# own last 10 %): seeds 0–287 and 432–719 plain walks 0.7 s apart, seeds 288–383 walks among 6
# floor obstacles put in front of objects, seeds 384–431 approaches past such an obstacle to
# the object behind it, 0.3 s apart (three worlds have no room for one: skipped). Even seeds a
# robot (0.25–0.6 m, pinhole 75–100° or 30 % fisheye 170–200°), odd seeds a walking person
# (1.45–1.75 m, 8–25° down, pinhole 60–80°).
walk() { # seed extra-args...
  local s=$1 carrier=human; shift
  if [ $((s % 2)) -eq 0 ]; then carrier=robot; fi
  $L sim walk --seed "$s" --scene "${scenes[$((s % 4))]}" --carrier $carrier --frames 60 \
    --size 224 --out "$WORK/walks/w$s" "$@" > /dev/null
}
for s in $(seq 0 287) $(seq 432 719); do walk "$s" --interval-s 0.7; done
for s in $(seq 288 383); do walk "$s" --interval-s 0.7 --clutter 6 2> /dev/null; done
for s in $(seq 384 431); do
  walk "$s" --interval-s 0.3 --clutter 6 --approach 2> /dev/null || echo "w$s: no approach in this world, skipped" >&2
done
# 288 more walks among 6 floor obstacles (seeds 720–911, 0.7 s apart) and past one to the
# object behind it (seeds 912–1007, 0.3 s apart), labeled as a fourth dataset.
for s in $(seq 720 911); do walk "$s" --interval-s 0.7 --clutter 6 2> /dev/null; done
for s in $(seq 912 1007); do
  walk "$s" --interval-s 0.3 --clutter 6 --approach 2> /dev/null || echo "w$s: no approach in this world, skipped" >&2
done
walks() { for s in $(seq "$1" "$2"); do if [ -d "$WORK/walks/w$s" ]; then echo "$WORK/walks/w$s"; fi; done | paste -sd,; }
$L label --walk "$(walks 0 287)" --out "$WORK/labeled" --quality
K=(--config weights/label/keep_obstacles.toml)
$L label --walk "$(walks 288 431)" --out "$WORK/labeled_clutter" --quality "${K[@]}"
$L label --walk "$(walks 432 719)" --out "$WORK/labeled_more" --quality
$L label --walk "$(walks 720 1007)" --out "$WORK/labeled_clutter2" --quality "${K[@]}"
$L data stats "$WORK/labeled" --out "$WORK/nouns.png"
$L train --config weights/pretrain.toml --root "$WORK"
$L train --config weights/finetune.toml --root "$WORK"
$L train --config weights/finetune_col.toml --root "$WORK"
$L train --config weights/finetune_obstacles.toml --root "$WORK"
# On-policy walks: the J_col-20 policy drives one obstacle and one last-mile episode (wide
# start) in each of training worlds 2000–2399 with the evaluation camera at 224×224; the
# frames it visits (every 0.3 s) are labeled like any walk.
$L sim drive --weights "$WORK/finetune_col/policy.safetensors" --first-seed 2000 --seeds 400 \
  --out "$WORK/walks_policy"
$L label --walk "$(ls -d "$WORK"/walks_policy/p* | paste -sd,)" --out "$WORK/labeled_policy" --quality "${K[@]}"
$L train --config weights/finetune_on_policy.toml --root "$WORK"
$L sim drive --weights "$WORK/finetune_on_policy/policy.safetensors" --first-seed 2400 --seeds 400 \
  --out "$WORK/walks_policy2"
$L label --walk "$(ls -d "$WORK"/walks_policy2/p* | paste -sd,)" --out "$WORK/labeled_policy2" --quality "${K[@]}"
$L train --config weights/finetune_swerve.toml --root "$WORK"
$L sim drive --weights "$WORK/finetune_swerve/policy.safetensors" --first-seed 2800 --seeds 400 \
  --out "$WORK/walks_policy3"
$L label --walk "$(ls -d "$WORK"/walks_policy3/p* | paste -sd,)" --out "$WORK/labeled_policy3" --quality "${K[@]}"
$L train --config weights/finetune_clearance.toml --root "$WORK"
$L sim drive --weights "$WORK/finetune_clearance/policy.safetensors" --first-seed 3200 --seeds 400 \
  --out "$WORK/walks_policy4"
$L label --walk "$(ls -d "$WORK"/walks_policy4/p* | paste -sd,)" --out "$WORK/labeled_policy4" --quality "${K[@]}"
$L train --config weights/finetune_policy4.toml --root "$WORK"
$L train --config weights/finetune_relational.toml --root "$WORK"
cp "$WORK/finetune_relational/policy.safetensors" weights/tiny.safetensors
for first in 0 100 200 300; do
  $L eval --weights weights/tiny.safetensors --seeds 4 --first-seed $first --start wide,narrow \
    --out "$WORK/eval/s$first"
done
