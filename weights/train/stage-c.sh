#!/usr/bin/env bash
# Stage C (issue #15) for one condition: a stage-B generator (INIT) fine-tuned on the dataset's
# vessel windows with the airlight jittered (data/CONDITION-crops-jitter) and the simulator's
# aligned pairs (data/sim-CONDITION) together, so that one generator serves the dataset and the
# closed loop; weights/README.md says how haze_pairs and sim_dataset make both. The stage-B
# losses: L1 + W x the term through the frozen YOLOv5s + 20 % identity pairs + adversarial
# weight 0.01, no rotations. Resumes exactly from its checkpoint where one is there.
# Usage: [RUNS=DIR] [DETECTION_WEIGHT=W] [HEAD_WEIGHT=H] [SIM=SET] \
#          bash weights/train/stage-c.sh fog|sand EPOCHS INIT [NAME]
#   writes DIR/CONDITION-c[-NAME]/ (DIR defaults to runs), one generator per epoch; W
#   (default 0.1) weighs the feature term through the frozen YOLOv5s and H (default 0) its head
#   term (objectness and boat class against the clear frame's); SET (default sim-CONDITION) names
#   the simulator's pairs under data/.
set -euo pipefail
cd "$(dirname "$0")/../.."
cond=$1 epochs=$2 init=$3 name=${4:+-$4} runs=${RUNS:-runs} sim=${SIM:-sim-$1}
dir=$runs/$cond-c$name
ckpt=$dir/dehaze-$cond.ckpt.safetensors
train=(cargo run --release --example train_dehazer -- --data "data/$cond-crops-jitter"
  --data "data/$sim" --epochs "$epochs" --detector weights/yolov5s.safetensors
  --out "$dir/dehaze-$cond.safetensors" --keep-epochs)
if [ -s "$ckpt" ]; then
  "${train[@]}" --resume "$ckpt"
else
  "${train[@]}" --init "$init" --size 256x192 --crop --no-rotate \
    --detection-weight "${DETECTION_WEIGHT:-0.1}" --detection-head-weight "${HEAD_WEIGHT:-0}" \
    --identity-fraction 0.2 --adv-weight 0.01 --mse-weight 0 --l1-weight 1 --seed 0
fi
