#!/usr/bin/env bash
# Two builds of examples/bench against each other on one model, in short alternating pairs (a
# burst of the machine's neighbours then spoils a pair, not a whole side): each pair runs A then
# B with RUNS timed runs each; prints every pair's medians and B/A, then the median of the ratios.
# Usage: bash tools/ab_bench.sh BENCH_A BENCH_B PAIRS [bench args, e.g. --model yolov5s --size 640x640 --runs 3]
set -euo pipefail
a=$1 b=$2 pairs=$3
shift 3
ratios=()
for i in $(seq "$pairs"); do
  ma=$("$a" --device flex "$@" | grep -o 'median_ms=[0-9.]*' | cut -d= -f2)
  mb=$("$b" --device flex "$@" | grep -o 'median_ms=[0-9.]*' | cut -d= -f2)
  r=$(python3 -c "print(round($mb / $ma, 3))")
  ratios+=("$r")
  echo "pair=$i a_ms=$ma b_ms=$mb b_over_a=$r"
done
python3 -c "import statistics, sys; r = sorted(map(float, sys.argv[1:])); print('pairs=%d median_b_over_a=%.3f quartiles=%.3f-%.3f' % (len(r), statistics.median(r), r[len(r) // 4], r[(3 * len(r)) // 4]))" "${ratios[@]}"
