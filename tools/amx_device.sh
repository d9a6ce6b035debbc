#!/usr/bin/env bash
# The AMX checks of issue #18 on a machine that has AMX-BF16 (the `device` tool's, when a session
# is lent one: it has no Rust toolchain, so the binaries are built here and carried).
#
#   bash tools/amx_device.sh prepare   # here: builds, strips and copies the binaries to .device/
#   bash tools/amx_device.sh run       # there (device run, carry [".device"]): prints the CPU's
#                                      # AMX flags, runs the tile kernel's tests on the hardware,
#                                      # then yolov5s and the generator in bf16 on AMX and on
#                                      # VDPBF16PS (USV_VISION_AMX=off) alternating, and f32
#
# `run` writes its log to $OUT/amx.log where $OUT is set (the device tool's result folder).
set -euo pipefail
cd "$(dirname "$0")/.."
dir=.device
case "${1:-}" in
prepare)
    target=${CARGO_TARGET_DIR:-target}
    grep -qx "/$dir/" .git/info/exclude 2>/dev/null || echo "/$dir/" >>.git/info/exclude
    cargo build --release --example bench
    tests=$(cargo test --release --lib --no-run --message-format=json 2>/dev/null |
        python3 -c 'import json,sys
for l in sys.stdin:
    m = json.loads(l)
    if m.get("reason") == "compiler-artifact" and m["target"]["kind"] == ["lib"] and m.get("executable"):
        print(m["executable"])' | tail -1)
    mkdir -p "$dir"
    strip -o "$dir/bench" "$target/release/examples/bench"
    strip -o "$dir/lib-tests" "$tests"
    du -ch "$dir"/* | tail -1
    ;;
run)
    log=${OUT:-/tmp}/amx.log
    {
        grep -o 'amx[a-z0-9_]*\|avx512_bf16' /proc/cpuinfo | sort | uniq -c
        nproc
        # The tile kernel against f64 sums, emulated and on the hardware; the whole pairs path
        # on the emulation; the peaks.
        "$dir/lib-tests" conv::amx conv::tests::bf16 conv::peak --nocapture --test-threads 1
        export RAYON_NUM_THREADS=${THREADS:-2}
        for round in 1 2 3; do
            for model in "yolov5s 640x640" "generator 512x384"; do
                set -- $model
                echo "round $round $1"
                "$dir/bench" --model "$1" --size "$2" --precision bf16 --runs 10
                USV_VISION_AMX=off "$dir/bench" --model "$1" --size "$2" --precision bf16 --runs 10
                "$dir/bench" --model "$1" --size "$2" --precision f32 --runs 10
            done
        done
        "$dir/bench" --model yolov5s --size 640x640 --precision bf16 --runs 10 --layers
    } 2>&1 | tee "$log"
    ;;
*)
    echo "usage: $0 prepare|run" >&2
    exit 2
    ;;
esac
