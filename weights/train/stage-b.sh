#!/usr/bin/env bash
# Stage B (issue #15) for one condition: from the identity warm start (identity.sh), on vessel
# windows of the dataset's clear frames hazed as fitted to its real hazy frames
# (data/CONDITION-crops[-NAME]: weights/README.md says how haze_pairs makes them); L1 + 0.1 x the
# term through the frozen YOLOv5s + 20 % identity pairs + adversarial weight 0.01, no rotations.
# Resumes exactly from its checkpoint where one is there (after every epoch).
# Usage: [RUNS=DIR] bash weights/train/stage-b.sh fog|sand EPOCHS [NAME]
#   reads data/CONDITION-crops-NAME (data/CONDITION-crops without NAME),
#   writes DIR/CONDITION-b-NAME/ (DIR/CONDITION-b/ without NAME); DIR defaults to runs.
set -euo pipefail
cd "$(dirname "$0")/../.."
cond=$1 epochs=$2 name=${3:+-$3} runs=${RUNS:-runs}
dir=$runs/$cond-b$name
ckpt=$dir/dehaze-$cond.ckpt.safetensors
train=(cargo run --release --example train_dehazer -- --data "data/$cond-crops$name"
  --epochs "$epochs" --detector weights/yolov5s.safetensors --out "$dir/dehaze-$cond.safetensors" --keep-epochs)
if [ -s "$ckpt" ]; then
  "${train[@]}" --resume "$ckpt"
else
  "${train[@]}" --init "$runs/identity/identity.safetensors" --size 256x192 --crop --no-rotate \
    --detection-weight 0.1 --identity-fraction 0.2 --adv-weight 0.01 --mse-weight 0 \
    --l1-weight 1 --seed 0
fi
