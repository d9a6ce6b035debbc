#!/usr/bin/env bash
# Scores a generator where the stages choose their epochs: boat found, PSNR, SSIM, MSE and the
# border seam (`evaluate`) on the 30 held-out far and 30 near simulator frames of COND and on the
# dataset's held-out real frames 251-275, with a strip of far frames to look at.
# Usage: [BIN=DIR] bash weights/train/score.sh fog|sand WEIGHTS NAME
#   writes weights/train/NAME-{far,near,real}.json and NAME-far.png, and NAME-light.json where
#   stage-h.sh's light held-out set (LIGHT=N) is there
set -euo pipefail
cd "$(dirname "$0")/../.."
cond=$1 weights=$2 name=$3
. weights/train/common.sh
case $cond in fog) real=Foggy ;; sand) real=Sand_Storm ;; *) echo "fog or sand, not $cond" >&2; exit 2 ;; esac
score() {
  run evaluate -- --method gan --weights "$weights" --detector weights/yolov5s.safetensors "$@"
}
score --data "data/sim-$cond-far640-val" --json "weights/train/$name-far.json" \
  --samples "weights/train/$name-far.png"
score --data "data/sim-$cond-near640-val" --json "weights/train/$name-near.json"
score --data "../shared/data/usv_dataset_train/$real" --frames 251-275 --json "weights/train/$name-real.json"
sets=(far near real)
if [ -d "data/sim-$cond-light640-val" ]; then
  score --data "data/sim-$cond-light640-val" --json "weights/train/$name-light.json"
  sets+=(light)
fi
for set in "${sets[@]}"; do
  python3 -c "import json, sys; d = json.load(open(sys.argv[1])); print(sys.argv[2], *(f'{k}={d[k]:.4g}' for k in ('psnr', 'ssim', 'mse', 'detect_output', 'border_seam')))" \
    "weights/train/$name-$set.json" "$set"
done
