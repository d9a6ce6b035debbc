#!/usr/bin/env bash
# Stage W (sand, issue #15): the whole generator, from candidates/dehaze-sand-g2, on stage G's
# sets. g2's quarter tail brought the near dhow back, but the far one sits inside a band of
# blotches along the horizon that j1's trunk paints and the tail cannot undo; here every layer
# trains. A full step at 640x480 costs about 6x one at 256x192, so the frames are 256x192 windows,
# drawn to hold the vessel's box where the set records one (--crop-vessel: the simulator's
# pairs; the dataset's windows are cropped anywhere), which puts the horizon and the vessel
# in each step. Stage G's loss otherwise: L1 + MSE with the vessel's box counted 21x and the
# detector's head term at weight 1 against the clear frames' detections, at the rate a fine-tune
# can stand (2e-5, fog's stage G). Seeded; resumes exactly from its checkpoint where one is there.
# Usage: [RUNS=DIR] [BIN=DIR] bash weights/train/stage-w-sand.sh EPOCHS
#   makes stage G's sets where missing (common.sh: sand_sets) and writes DIR/sand-w/ (DIR
#   defaults to runs), one generator per epoch.
set -euo pipefail
cd "$(dirname "$0")/../.."
epochs=$1 runs=${RUNS:-runs}
dir=$runs/sand-w
g2=weights/candidates/dehaze-sand-g2.safetensors
. weights/train/common.sh
sand_sets
train_stage "$dir/dehaze-sand.safetensors" -- --data data/sim-sand-far640-png \
  --data data/sim-sand-near640-png --data data/sand-crops640 --epochs "$epochs" \
  --detector weights/yolov5s.safetensors -- \
  --init "$g2" --size 256x192 --crop --crop-vessel --no-rotate --adv-weight 0 \
  --mse-weight 1 --l1-weight 1 --vessel-weight 20 --lr-g 2e-5 --seed 17 \
  --detection-weight 0 --detection-head-weight 1
