#!/usr/bin/env bash
# Stage H' (issue #15, fog): candidates/dehaze-fog-r1 fine-tuned on, with the dataset's own
# 640x480 windows added (aligned synthetic haze, targets their clear frames) so that the real
# frames' scores come back, and fog-r's simulator frames kept with r1's own outputs as their
# targets, so that what r1 does in the simulator stays. The quarter tail alone, whole frames,
# L1 + MSE with the vessel's box counted 21x, the detector's head term at weight 1 against the
# targets' own detections, learning rate 2e-5 (stage G's). Seeded; resumes exactly from its
# checkpoint where one is there.
# Usage: [RUNS=DIR] bash weights/train/stage-h.sh EPOCHS
#   makes data/sim-fog-{far,near}640-{png,val,r1}, their first-90 / first-45 subsets and
#   data/fog-crops640 where missing, and
#   writes DIR/fog-t/ (DIR defaults to runs), one generator per epoch.
set -euo pipefail
cd "$(dirname "$0")/../.."
epochs=$1 runs=${RUNS:-runs}
dir=$runs/fog-t
r1=weights/candidates/dehaze-fog-r1.safetensors
. weights/train/common.sh
sim fog sim-fog-far640-png 300 95-130 90-140 41
sim fog sim-fog-near640-png 150 120-250 40-100 43
sim fog sim-fog-far640-val 30 95-130 90-140 51
sim fog sim-fog-near640-val 30 120-250 40-100 53
[ -d data/fog-crops640 ] || run haze_pairs -- --data ../shared/data/usv_dataset_train/Foggy \
  --weather fog --out data/fog-crops640 --exclude 251-275 --crop 640x480 --per-frame 2 --seed 5
for set in far near; do
  src=data/sim-fog-${set}640-png dst=data/sim-fog-${set}640-r1 base=$dir/base-$set
  [ -f "$dst/done" ] && continue
  mkdir -p "$dst/Hazed" "$dst/Clear" "$base"
  run dehaze -- --method gan --weights "$r1" --output "$base" "$src"/Hazed/*.png
  for f in "$src"/Hazed/*_indoor_hazy.png; do
    n=$(basename "$f" _indoor_hazy.png)
    cp "$f" "$dst/Hazed/"
    cp "$base/${n}_indoor_hazy.png" "$dst/Clear/${n}_indoor_GT.png"
  done
  cp "$src/boxes.csv" "$dst/"
  touch "$dst/done"
done
# An epoch of the first 90 far and 45 near frames with the 138 windows: 273 steps, which fit
# one session of this 2-core machine (the whole sets, 588 steps, took 2 h at 0.08 steps/s).
for set in far:90 near:45; do
  s=${set%%:*} k=${set##*:}
  src=data/sim-fog-${s}640-r1 dst=data/sim-fog-${s}640-r1-first$k
  [ -d "$dst" ] && continue
  mkdir -p "$dst/Clear" "$dst/Hazed"
  for n in $(seq 1 "$k"); do
    ln -sf "../../../$src/Clear/${n}_indoor_GT.png" "$dst/Clear/"
    ln -sf "../../../$src/Hazed/${n}_indoor_hazy.png" "$dst/Hazed/"
  done
  awk -F, -v k="$k" 'NR == 1 || $1 <= k' "$src/boxes.csv" > "$dst/boxes.csv"
done
ckpt=$dir/dehaze-fog.ckpt.safetensors
train=(run train_dehazer -- --data data/sim-fog-far640-r1-first90
  --data data/sim-fog-near640-r1-first45 --data data/fog-crops640 --epochs "$epochs" --detector weights/yolov5s.safetensors
  --out "$dir/dehaze-fog.safetensors" --keep-epochs)
if [ -s "$ckpt" ]; then
  "${train[@]}" --resume "$ckpt"
else
  "${train[@]}" --init "$r1" --size 640x480 --no-rotate --train-only quarter --adv-weight 0 \
    --mse-weight 1 --l1-weight 1 --vessel-weight 20 --lr-g 2e-5 --seed 15 \
    --detection-weight 0 --detection-head-weight 1
fi
