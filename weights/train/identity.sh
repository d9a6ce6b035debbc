#!/usr/bin/env bash
# Stage A (issue #15): the identity warm start, L1 only, on the clear frames of both conditions
# (data/fog-pairs and data/sand-pairs: weights/README.md says how haze_pairs makes them).
# Usage: [RUNS=DIR] bash weights/train/identity.sh   (writes DIR/identity/, default runs/)
set -euo pipefail
cd "$(dirname "$0")/../.."
runs=${RUNS:-runs}
cargo run --release --example train_dehazer -- --data data/fog-pairs --data data/sand-pairs \
  --epochs 1 --size 256x192 --crop --identity-fraction 1 --adv-weight 0 --mse-weight 0 \
  --l1-weight 1 --seed 0 --out "$runs/identity/identity.safetensors"
