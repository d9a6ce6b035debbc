#!/usr/bin/env bash
# Which generator learning rates a fine-tune can stand (issue #15, stage G). Trains the same
# short run at each rate, and at a rate too small to move any weight (the start's own loss),
# then prints each epoch's mean L1 per rate. A rate whose L1 climbs above the start's wrecks
# the generator faster than it learns: every run of stages E and F did that.
# Usage: [RUNS=DIR] bash weights/train/lr-probe.sh INIT "LR..." EPOCHS TRAIN_DEHAZER_ARGS...
#   e.g. bash weights/train/lr-probe.sh G.safetensors "1e-4 2e-5" 3 --data D --size 640x480 \
#        --no-rotate --train-only quarter --adv-weight 0 --mse-weight 1 --vessel-weight 20
#   writes DIR/lr-probe/LR/ (DIR defaults to runs).
set -euo pipefail
cd "$(dirname "$0")/../.."
init=$1 rates=$2 epochs=$3
shift 3
dir=${RUNS:-runs}/lr-probe
mkdir -p "$dir"
for lr in 1e-12 $rates; do
  # Nothing moves at this rate: one epoch measures the start's loss.
  e=$epochs; [ "$lr" = 1e-12 ] && e=1
  cargo run --release --example train_dehazer -- "$@" --init "$init" --epochs "$e" \
    --lr-g "$lr" --seed 12 --out "$dir/$lr/g.safetensors" > "$dir-$lr.log" 2>&1 ||
    { cat "$dir-$lr.log"; exit 1; }
  # columns of the losses: epoch,step,g_loss,d_loss,l1,...
  awk -F, -v lr="$lr" 'NR > 1 { s[$1] += $5; n[$1]++ }
    END { printf "lr %s: mean L1 per epoch", lr; for (e = 1; e in n; e++) printf " %.4f", s[e] / n[e]; print "" }' \
    "$dir/$lr/g.losses.csv"
done
