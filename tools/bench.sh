#!/usr/bin/env bash
# BENCHMARKS.md's rows: examples/bench against ONNX Runtime (../shared/peers/ort_bench.py,
# same thread count), alternating invocations in one session (ours, ORT, ours, ORT, ...),
# each the median of N runs on fresh inputs after 2 warm-ups; peak memory of each process
# from getrusage. Prints one line per invocation; `python3 tools/bench_table.py LOG` makes the table.
# Usage: bash tools/bench.sh [ROUNDS (3)] [RUNS (10)] > bench.log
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
# The sgemm rate at the start and the end: the table's fraction of the peak uses their mean.
"$py" tools/sgemm_peak.py "$threads"
for r in $(seq "$rounds"); do
  peak "$bin" --model yolov5s --size 640x640 --device flex --runs "$runs"
  peak "$py" "$peers/ort_bench.py" "$peers/yolov5s-640.onnx" 3 640 640 --runs "$runs" --threads "$threads"
  peak "$bin" --model generator --size 512x384 --device flex --runs "$runs"
  peak "$py" "$peers/ort_bench.py" "$peers/dehaze-generator-zero-weights.onnx" 3 384 512 --runs "$runs" --threads "$threads"
done
# Once each: the unfused form, the other models, the other CPU backend.
peak "$bin" --model yolov5s --size 640x640 --device flex --runs "$runs" --unfused
peak "$bin" --model generator --size 512x384 --device flex --runs "$runs" --unfused
peak "$bin" --model yolov5n --size 640x640 --device flex --runs "$runs"
peak "$bin" --model discriminator --size 256x256 --device flex --runs "$runs"
peak "$bin" --model generator --size 1120x832 --device flex --runs 3
peak "$bin" --model yolov5s --size 640x640 --device ndarray --runs "$runs"
peak "$bin" --model yolov5n --size 640x640 --device ndarray --runs "$runs"
peak "$bin" --model discriminator --size 256x256 --device ndarray --runs "$runs"
peak "$bin" --model generator --size 512x384 --device ndarray --runs 3
peak "$bin" --model yolov5s --size 320x320 --device wgpu --runs 3
peak "$bin" --model yolov5s --size 320x320 --device wgpu --runs 3 --precision f16
"$py" tools/sgemm_peak.py "$threads"
