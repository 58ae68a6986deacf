#!/usr/bin/env bash
# Rebuilds weights/tiny.safetensors the way it was made: film action-free walks in training
# worlds, label them with `lelan label`, pre-train tiny() without J_col, fine-tune with J_col,
# evaluate on held-out worlds. About 50 minutes on a 2-core CPU. Usage: weights/reproduce.sh [WORK]
set -euo pipefail
cd "$(dirname "$0")/.."
WORK=${1:-runs/default}
mkdir -p "$WORK/walks"
cargo build --release -p lelan
L=target/release/lelan
scenes=(office entrance_hall home outside)
# 288 walks, 60 frames 0.7 s apart: even seeds a robot (0.25–0.6 m, pinhole 75–100° or 30 %
# fisheye 170–200°), odd seeds a walking person (1.45–1.75 m, 8–25° down, pinhole 60–80°).
for s in $(seq 0 287); do
  if [ $((s % 2)) -eq 0 ]; then carrier=robot; else carrier=human; fi
  $L sim walk --seed "$s" --scene "${scenes[$((s % 4))]}" --carrier $carrier --frames 60 \
    --interval-s 0.7 --size 224 --out "$WORK/walks/w$s" > /dev/null
done
$L label --walk "$(ls -d "$WORK"/walks/w* | paste -sd,)" --out "$WORK/labeled" --quality
$L data stats "$WORK/labeled" --out "$WORK/nouns.png"
sed "s#/tmp/runs#$WORK#g; s#/tmp/lelan_data/labeled#$WORK/labeled#g" weights/pretrain.toml > "$WORK/pretrain.toml"
sed "s#/tmp/runs#$WORK#g; s#/tmp/lelan_data/labeled#$WORK/labeled#g" weights/finetune.toml > "$WORK/finetune.toml"
$L train --config "$WORK/pretrain.toml"
$L train --config "$WORK/finetune.toml"
cp "$WORK/finetune/policy.safetensors" weights/tiny.safetensors
$L eval --weights weights/tiny.safetensors --seeds 4 --out "$WORK/eval"
