# Sourced by the stage scripts (from the repository's root): how they run the examples and make
# their data sets.
# BIN=DIR runs prebuilt examples from DIR (a copy, so that rebuilding the crate meanwhile cannot
# change them mid-run); otherwise cargo builds them with the test command's features.
run() {
  if [ -n "${BIN:-}" ]; then "$BIN/$1" "${@:3}"; else cargo run --release --features ndarray,wgpu --example "$@"; fi
}
# sim WEATHER DIR PAIRS VISIBILITY RANGE SEED: lossless 640x480 simulator pairs, where missing.
sim() {
  [ -d "data/$2" ] || run sim_dataset -- --out "data/$2" --pairs "$3" --weather "$1" \
    --visibility "$4" --range "$5" --size 640x480 --seed "$6" --png
}
# The sandstorm sets of stages G and H (sand): far, the sand sweep's failing cells (100-150 m of
# visibility from 80-120 m) and a margin; near, where the plain detector still finds the dhow;
# 30 held-out frames of each; the dataset's own 640x480 windows (aligned synthetic haze).
sand_sets() {
  sim sand sim-sand-far640-png 90 95-160 75-130 61
  sim sand sim-sand-near640-png 45 120-300 40-100 63
  sim sand sim-sand-far640-val 30 95-160 75-130 71
  sim sand sim-sand-near640-val 30 120-300 40-100 73
  [ -d data/sand-crops640 ] || run haze_pairs -- --data ../shared/data/usv_dataset_train/Sand_Storm \
    --weather sand --out data/sand-crops640 --exclude 251-275 --crop 640x480 --per-frame 2 --seed 5
}
# train_stage OUT -- ARGS... -- START_ARGS...: train_dehazer writing OUT and each epoch's
# generator beside it, resumed exactly from OUT's checkpoint where one is there, else started
# with START_ARGS too (the settings a checkpoint records).
train_stage() {
  local out=$1 args=()
  shift 2
  while [ "$1" != -- ]; do args+=("$1"); shift; done
  shift
  local ckpt=${out%.safetensors}.ckpt.safetensors
  if [ -s "$ckpt" ]; then
    run train_dehazer -- "${args[@]}" --out "$out" --keep-epochs --resume "$ckpt"
  else
    run train_dehazer -- "${args[@]}" --out "$out" --keep-epochs "$@"
  fi
}
