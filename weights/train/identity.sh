# Stage A (issue #15): identity warm start, L1 only, on the clear frames of both conditions.
cd /work/main
/tmp/trainbin/train_dehazer --data data/fog-pairs --data data/sand-pairs --epochs 1 --size 256x192 --crop \
  --identity-fraction 1 --adv-weight 0 --mse-weight 0 --l1-weight 1 --seed 0 \
  --out runs/identity/identity.safetensors
