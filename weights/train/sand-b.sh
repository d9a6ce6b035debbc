# Stage B (issue #15), sand: from the identity warm start, on vessel-centred synthetic-haze crops
# of the dataset's clear frames (haze fitted to its real hazy frames), L1 + the term through the
# frozen YOLOv5s + identity pairs + a small adversarial weight; no rotations. Resumable.
cd /work/main
B=/tmp/trainbin/train_dehazer
OUT=/root/usv-runs/sand-b/dehaze-sand.safetensors
if [ -s /root/usv-runs/sand-b/dehaze-sand.ckpt.safetensors ]; then
  $B --data data/sand-crops --resume /root/usv-runs/sand-b/dehaze-sand.ckpt.safetensors --epochs 1 \
    --detector weights/yolov5s.safetensors --out $OUT
else
  $B --data data/sand-crops --init /root/usv-runs/identity/identity.safetensors --epochs 1 \
    --size 256x192 --crop --no-rotate --detector weights/yolov5s.safetensors --detection-weight 0.1 \
    --identity-fraction 0.2 --adv-weight 0.01 --mse-weight 0 --l1-weight 1 --seed 0 --out $OUT
fi
