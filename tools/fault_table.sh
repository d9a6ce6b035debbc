#!/usr/bin/env bash
# Issue #19's fault table: each fault at the severity the issue states, and all of them at
# once, x seeds, in clear weather and in fog (150 m) with the main job's dehazer (DCP), each a
# run of examples/servo_sim (random geometry per seed). Writes weights/eval/faults/runs/*.json
# (a run already there is kept, so a stopped table resumes) and prints the markdown table
# (arrived, collisions, wrong target, time to arrive, lost events, smallest clearance), also
# saved as weights/eval/faults/table.md.
# With GAN_MEASURED=1 (the default) it adds the shipped fog GAN at its measured latency in fog.
# Usage: [CASES="clear 1000,fog 150"] [DEHAZE=dcp] [GAN_MEASURED=0|1] bash tools/fault_table.sh [SEEDS (default "0 1 2 3 4")]
set -euo pipefail
cd "$(dirname "$0")/.."
seeds=${1:-"0 1 2 3 4"}
dehaze=${DEHAZE:-dcp}
out=weights/eval/faults
mkdir -p "$out/runs"
# The test command's feature set, so its build is reused.
cargo build --release --features ndarray,wgpu --example servo_sim >&2
# A private copy, so rebuilding the crate meanwhile cannot change the binary mid-table.
bin=$(mktemp -d)/servo_sim
cp "${CARGO_TARGET_DIR:-target}/release/examples/servo_sim" "$bin"
faults=(
  "none:"
  "drop:--drop-frames 0.3"
  "frozen:--frozen-frames 0.1"
  "latency:--latency 0.5"
  "measured:--latency measured"
  "crossing:--distractor crossing"
  "anchored:--distractor anchored"
  "false:--false-boxes 0.2"
  "thruster:--thrust-left 0.6"
  "current:--current 0.3"
  "gyro:--gyro-bias 0.5"
  "all:--drop-frames 0.3 --frozen-frames 0.1 --latency 0.5 --distractor crossing --false-boxes 0.2 --thrust-left 0.6 --current 0.3 --gyro-bias 0.5"
)
IFS=, read -ra cases <<< "${CASES:-clear 1000,fog 150}"
for case in "${cases[@]}"; do
  set -- $case
  weather=$1 visibility=$2
  method=$dehaze
  [ "$weather" = clear ] && method=none
  for fault in "${faults[@]}"; do
    name=${fault%%:*} flags=${fault#*:}
    for seed in $seeds; do
      f=$out/runs/$weather-$name-$method-s$seed.json
      [ -s "$f" ] && continue
      # shellcheck disable=SC2086
      "$bin" --weather "$weather" --visibility "$visibility" --dehaze "$method" --seed "$seed" \
        $flags --json "$f" >&2
    done
  done
done
# The GAN on this CPU takes over a second a frame: at its measured latency most frames are skipped,
# and the loop must still arrive (fog only: the sand generator is not the shipped pipeline's yet).
if [ "${GAN_MEASURED:-1}" = 1 ]; then
  for seed in $seeds; do
    f=$out/runs/fog-measured-gan-s$seed.json
    [ -s "$f" ] || "$bin" --weather fog --visibility 150 --dehaze gan --seed "$seed" \
      --latency measured --json "$f" >&2
  done
fi
python3 - "$out/runs" "$seeds" <<'PY' | tee "$out/table.md"
import glob, json, os, sys
runs, seeds = sys.argv[1], sys.argv[2].split()
order = ["none", "drop", "frozen", "latency", "measured", "crossing", "anchored", "false",
         "thruster", "current", "gyro", "all"]
rows = {}
for f in glob.glob(os.path.join(runs, "*.json")):
    weather, name, method, seed = os.path.basename(f)[:-5].split("-")
    if seed[1:] not in seeds:
        continue
    rows.setdefault((weather, name, method), []).append(json.load(open(f)))
print("| weather | fault | dehazer | arrived | collisions | wrong target | mean time to arrive (s) | lost events | smallest clearance (m) |")
print("|---|---|---|---|---|---|---|---|---|")
for (w, name, m), rs in sorted(rows.items(), key=lambda kv: (kv[0][0], order.index(kv[0][1]))):
    ok = [r for r in rs if r["reached"]]
    t = f"{sum(r['time_s'] for r in ok) / len(ok):.1f}" if ok else "-"
    clearance = min(r.get("min_clearance_m") or float("inf") for r in rs)
    print(f"| {w} | {name} | {m} | {len(ok)}/{len(rs)} | {sum(r['collision'] for r in rs)} | "
          f"{sum(r.get('wrong_target', False) for r in rs)} | {t} | "
          f"{sum(r['lost_events'] for r in rs)} | {clearance:.1f} |")
failed = [(os.path.basename(f)) for f in sorted(glob.glob(os.path.join(runs, "*.json")))
          if not json.load(open(f))["reached"] or json.load(open(f))["collision"]]
if failed:
    print("\nRuns that did not arrive: " + ", ".join(failed))
PY
