#!/usr/bin/env bash
# BENCHMARKS.md's rows: examples/bench (f32 and bf16) against ONNX Runtime and OpenVINO
# (../shared/peers/ort_bench.py, ov_bench.py; same thread count), alternating invocations in
# one session (ours, ours bf16, ORT, OpenVINO f32, OpenVINO bf16, ours, ...),
# each the median of N runs on fresh inputs after 2 warm-ups; peak memory of each process
# from getrusage. Prints one line per invocation; `python3 tools/bench_table.py LOG` makes the table.
# Usage: bash tools/bench.sh [ROUNDS (3)] [RUNS (10)] > bench.log
# (ORT_PYTHON: a Python with onnxruntime and numpy, and openvino for its rows.)
set -euo pipefail
cd "$(dirname "$0")/.."
rounds=${1:-3}
runs=${2:-10}
peers=../shared/peers
py=${ORT_PYTHON:-python3}
threads=$(nproc)
cargo build --release --features ndarray,wgpu --example bench >&2
bin=${CARGO_TARGET_DIR:-target}/release/examples/bench
# Runs a command and appends its peak resident memory (MiB) to its output line.
peak() {
  "$py" -c 'import resource, subprocess, sys
out = subprocess.run(sys.argv[1:], capture_output=True, text=True)
sys.stderr.write(out.stderr)
rss = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
print(out.stdout.strip(), "process_peak_mib=%.0f" % rss, "rc=%d" % out.returncode)' "$@"
}
# The sgemm rate at the start and the end (each of our rows also logs the peak of the
# multiply-add its convolutions run on, measured in the same process: `peak` lines).
"$py" tools/sgemm_peak.py "$threads"
# OpenVINO (f32, and bf16: what it picks by default on a CPU with AMX or AVX512_BF16), where
# the Python has it.
ov=false
if "$py" -c 'import openvino' 2>/dev/null; then ov=true; else echo "openvino: not installed for $py, its rows skipped" >&2; fi
# One model at one size, alternating: ours in f32 and bf16, ONNX Runtime, OpenVINO f32 and bf16.
peers_round() {
  local model=$1 size=$2 onnx=$3 n=$4
  local w=${size%x*} h=${size#*x}
  peak "$bin" --model "$model" --size "$size" --device flex --runs "$n"
  peak "$bin" --model "$model" --size "$size" --device flex --runs "$n" --precision bf16
  peak "$py" "$peers/ort_bench.py" "$peers/$onnx" 3 "$h" "$w" --runs "$n" --threads "$threads"
  if $ov; then
    peak "$py" "$peers/ov_bench.py" "$peers/$onnx" 3 "$h" "$w" --runs "$n" --threads "$threads" --precision f32
    peak "$py" "$peers/ov_bench.py" "$peers/$onnx" 3 "$h" "$w" --runs "$n" --threads "$threads" --precision bf16
  fi
}
for r in $(seq "$rounds"); do
  peers_round yolov5s 640x640 yolov5s-640.onnx "$runs"
  peers_round generator 512x384 dehaze-generator-zero-weights.onnx "$runs"
  peers_round generator 1120x832 dehaze-generator-zero-weights.onnx 3
done
# Once each: the unfused form, the other models, the other CPU backend.
peak "$bin" --model yolov5s --size 640x640 --device flex --runs "$runs" --unfused
peak "$bin" --model generator --size 512x384 --device flex --runs "$runs" --unfused
peak "$bin" --model yolov5n --size 640x640 --device flex --runs "$runs"
peak "$bin" --model discriminator --size 256x256 --device flex --runs "$runs"
peak "$bin" --model yolov5s --size 640x640 --device ndarray --runs "$runs"
peak "$bin" --model yolov5n --size 640x640 --device ndarray --runs "$runs"
peak "$bin" --model discriminator --size 256x256 --device ndarray --runs "$runs"
peak "$bin" --model generator --size 512x384 --device ndarray --runs 3
peak "$bin" --model yolov5s --size 320x320 --device wgpu --runs 3
peak "$bin" --model yolov5s --size 320x320 --device wgpu --runs 3 --precision f16
"$py" tools/sgemm_peak.py "$threads"
