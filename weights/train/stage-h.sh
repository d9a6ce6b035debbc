#!/usr/bin/env bash
# Stage H' (issue #15): a generator that already finds the vessel in the simulator fine-tuned
# on, with the dataset's own 640x480 windows added (aligned synthetic haze, targets their clear
# frames) so that the real frames' scores come back, and its simulator frames kept with the
# start's own outputs as their targets, so that what it does in the simulator stays. The
# quarter tail alone, whole frames, L1 + MSE with the vessel's box counted 21x, the detector's
# head term at weight 1 against the targets' own detections, learning rate 2e-5 (fog's stage
# G). Fog starts from candidates/dehaze-fog-r1 (fog-r's sets: the first 90 far and 45 near
# frames), sand from candidates/dehaze-sand-g2 (stage G's sets, 90 far and 45 near). Seeded;
# resumes exactly from its checkpoint where one is there.
# Usage: [RUNS=DIR] [BIN=DIR] [INIT=W NAME=RUN SEED=S] [MARGIN=1] [SEAM=W] [EDGE=W] [FLAT=LINES]
#        [LIGHT=N [LIGHT_TARGET=clear|hazy]] bash weights/train/stage-h.sh fog|sand EPOCHS
#   makes the simulator sets, the start's outputs on them (data/sim-COND-{far,near}640-TAG, TAG
#   r1 or g2), their first-90 / first-45 subsets and data/COND-crops640 where missing, and
#   writes DIR/COND-t/ (DIR defaults to runs; DIR/RUN with NAME), one generator per epoch.
#   INIT starts the training from other weights (a stage H' generator), the simulator
#   targets staying the start's outputs; MARGIN=1 trains with the inference margin (--margin),
#   SEAM=W adds the seam term at weight W (--seam-weight), EDGE=W the edge term at weight W
#   (--edge-weight), FLAT=LINES takes the band out of the start's outputs' LINES outermost
#   lines a side (dehaze --flatten-seam; TAG r1f or g2f). LIGHT=N adds N simulator pairs of
#   light haze with the vessel close (250-400 m of visibility, 40-120 m), their targets the
#   simulator's own clear frames: what the generator must leave a plain view of (and 30 held out,
#   for score.sh). LIGHT_TARGET=hazy makes those pairs' targets their hazy frames themselves
#   (data/sim-COND-light640-png-N-identity): the identity, a frame the detector already reads
#   left as it is.
set -euo pipefail
cd "$(dirname "$0")/../.."
cond=$1 epochs=$2 runs=${RUNS:-runs}
. weights/train/common.sh
case $cond in
  fog)
    start=weights/candidates/dehaze-fog-r1.safetensors seed=15
    sim fog sim-fog-far640-png 300 95-130 90-140 41
    sim fog sim-fog-near640-png 150 120-250 40-100 43
    sim fog sim-fog-far640-val 30 95-130 90-140 51
    sim fog sim-fog-near640-val 30 120-250 40-100 53
    [ -d data/fog-crops640 ] || run haze_pairs -- --data ../shared/data/usv_dataset_train/Foggy \
      --weather fog --out data/fog-crops640 --exclude 251-275 --crop 640x480 --per-frame 2 --seed 5
    ;;
  sand)
    start=weights/candidates/dehaze-sand-g2.safetensors seed=18
    sand_sets
    ;;
  *) echo "stage-h: fog or sand, not $cond" >&2; exit 2 ;;
esac
tag=${start##*-} tag=${tag%.safetensors}
flat=()
[ -n "${FLAT:-}" ] && { tag=${tag}f; flat=(--flatten-seam "$FLAT"); }
dir=$runs/${NAME:-$cond-t} init=${INIT:-$start} seed=${SEED:-$seed}
extra=()
[ -n "${MARGIN:-}" ] && extra+=(--margin)
[ -n "${SEAM:-}" ] && extra+=(--seam-weight "$SEAM")
[ -n "${EDGE:-}" ] && extra+=(--edge-weight "$EDGE")
# retarget SRC TARGETS DST: SRC's hazy frames and boxes in DST, each frame's target the image of
# its name in TARGETS (`N_indoor_hazy.png`), then DST/done.
retarget() {
  mkdir -p "$3/Hazed" "$3/Clear"
  for f in "$1"/Hazed/*_indoor_hazy.png; do
    n=$(basename "$f" _indoor_hazy.png)
    cp "$f" "$3/Hazed/"
    cp "$2/${n}_indoor_hazy.png" "$3/Clear/${n}_indoor_GT.png"
  done
  cp "$1/boxes.csv" "$3/"
  touch "$3/done"
}
light=()
if [ -n "${LIGHT:-}" ]; then
  sim "$cond" "sim-$cond-light640-png-$LIGHT" "$LIGHT" 250-400 40-120 65
  sim "$cond" "sim-$cond-light640-val" 30 250-400 40-120 75
  lset=data/sim-$cond-light640-png-$LIGHT
  if [ "${LIGHT_TARGET:-clear}" = hazy ]; then
    src=$lset lset=$lset-identity
    [ -f "$lset/done" ] || retarget "$src" "$src/Hazed" "$lset"
  fi
  light=(--data "$lset")
fi
for set in far near; do
  src=data/sim-$cond-${set}640-png dst=data/sim-$cond-${set}640-$tag base=$dir/base-$set
  [ -f "$dst/done" ] && continue
  mkdir -p "$base"
  run dehaze -- --method gan --weights "$start" "${flat[@]}" --output "$base" "$src"/Hazed/*.png
  retarget "$src" "$base" "$dst"
done
# An epoch of the first 90 far and 45 near frames with the dataset's windows: about 280 steps,
# which fit one session of this 2-core machine (fog's whole sets, 588 steps, took 2 h at 0.08
# steps/s).
for set in far:90 near:45; do
  s=${set%%:*} k=${set##*:}
  src=data/sim-$cond-${s}640-$tag dst=data/sim-$cond-${s}640-$tag-first$k
  [ -d "$dst" ] && continue
  mkdir -p "$dst/Clear" "$dst/Hazed"
  for n in $(seq 1 "$k"); do
    ln -sf "../../../$src/Clear/${n}_indoor_GT.png" "$dst/Clear/"
    ln -sf "../../../$src/Hazed/${n}_indoor_hazy.png" "$dst/Hazed/"
  done
  awk -F, -v k="$k" 'NR == 1 || $1 <= k' "$src/boxes.csv" > "$dst/boxes.csv"
done
train_stage "$dir/dehaze-$cond.safetensors" -- --data "data/sim-$cond-far640-$tag-first90" \
  --data "data/sim-$cond-near640-$tag-first45" --data "data/$cond-crops640" "${light[@]}" --epochs "$epochs" \
  --detector weights/yolov5s.safetensors -- \
  --init "$init" --size 640x480 --no-rotate --train-only quarter --adv-weight 0 \
  --mse-weight 1 --l1-weight 1 --vessel-weight 20 --lr-g 2e-5 --seed "$seed" \
  --detection-weight 0 --detection-head-weight 1 "${extra[@]}"
