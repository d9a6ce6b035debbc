#!/usr/bin/env bash
# Runs the cargo-fuzz targets (weights, letterbox, nms, servo) for SECONDS each, two at a time,
# starting from the committed corpora in tests/fixtures/fuzz/<target>/ (new inputs go to
# fuzz/corpus/<target>/, git-ignored). A crash leaves its input in fuzz/artifacts/<target>/:
# copy it to tests/fixtures/fuzz/<target>/ so tests/fuzz_regressions.rs keeps replaying it.
# Needs the nightly toolchain and cargo-fuzz (`cargo install cargo-fuzz`).
# Usage: bash tools/fuzz.sh [SECONDS (default 600)] [TARGET...]
set -euo pipefail
cd "$(dirname "$0")/../fuzz"
secs=${1:-600}
shift || true
targets=("$@")
[ ${#targets[@]} -gt 0 ] || targets=(weights letterbox nms servo)
export CARGO_TARGET_DIR=${FUZZ_TARGET_DIR:-${CARGO_TARGET_DIR:-target}-fuzz}
# No sanitizer: the crate is safe Rust; the targets check the crate's own promises.
cargo +nightly fuzz build -O -s none
run() {
  local t=$1
  mkdir -p "corpus/$t" "artifacts/$t"
  cargo +nightly fuzz run -O -s none "$t" "corpus/$t" "../tests/fixtures/fuzz/$t" -- \
    -max_total_time="$secs" -max_len=65536 -rss_limit_mb=4096 -timeout=30 -print_final_stats=1 \
    > "artifacts/$t/log.txt" 2>&1 && echo "$t: no crash in $secs s ($(grep -o 'stat::number_of_executed_units: *[0-9]*' "artifacts/$t/log.txt" | grep -o '[0-9]*$') runs)" \
    || { echo "$t: FAILED, see fuzz/artifacts/$t/"; tail -20 "artifacts/$t/log.txt"; return 1; }
}
status=0
for ((i = 0; i < ${#targets[@]}; i += 2)); do
  run "${targets[i]}" & a=$!
  b=""
  if [ $((i + 1)) -lt ${#targets[@]} ]; then run "${targets[i + 1]}" & b=$!; fi
  wait $a || status=1
  [ -z "$b" ] || wait $b || status=1
done
exit $status
