#!/usr/bin/env bash
# Stage G+H' for sand (issue #15): fog's two closing stages in one run, from
# candidates/dehaze-sand-j1 (stage B on the dataset's jittered windows). The simulator's
# sandstorm pairs at 640x480 (far: the band where the plain detector fails in the sand sweep;
# near: where it still finds the dhow) with their aligned clear frames as targets, and the
# dataset's own 640x480 windows (aligned synthetic haze, targets their clear frames), so that the
# real frames keep j1's scores. Fog's stage G took j1's role from its start's outputs plus the
# stretch's detail; in sand that base is no use: j1 paints the simulator's orange sky grey and
# smears the far dhow white (none of 30 held-out far frames found; the camera frame 1, DCP and
# the local-contrast stretch 1 each). Fog's other settings: the quarter tail alone,
# whole frames, L1 + MSE with the vessel's box counted 21x, the detector's head term at weight 1
# against the targets' own detections. Learning rate 1e-4: the targets sit far from j1's
# outputs, where fog's fine-tunes started next to theirs. Seeded; resumes exactly from its
# checkpoint where one is there.
# Usage: [RUNS=DIR] [BIN=DIR] bash weights/train/stage-g-sand.sh EPOCHS
#   makes data/sim-sand-{far,near}640-{png,val} and data/sand-crops640 where missing, and
#   writes DIR/sand-g/ (DIR defaults to runs), one generator per epoch.
set -euo pipefail
cd "$(dirname "$0")/../.."
epochs=$1 runs=${RUNS:-runs}
dir=$runs/sand-g
j1=weights/candidates/dehaze-sand-j1.safetensors
# BIN=DIR: prebuilt examples (common.sh).
. weights/train/common.sh
sand_sets
train_stage "$dir/dehaze-sand.safetensors" -- --data data/sim-sand-far640-png \
  --data data/sim-sand-near640-png --data data/sand-crops640 --epochs "$epochs" \
  --detector weights/yolov5s.safetensors -- \
  --init "$j1" --size 640x480 --no-rotate --train-only quarter --adv-weight 0 \
  --mse-weight 1 --l1-weight 1 --vessel-weight 20 --lr-g 1e-4 --seed 16 \
  --detection-weight 0 --detection-head-weight 1
