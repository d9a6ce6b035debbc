#!/usr/bin/env bash
# The README's closed-loop table: weather x visibility x dehazer -> success, time, detected
# fraction, over a few seeds of examples/servo_sim (random geometry per seed: 100-140 m,
# within 30 degrees of the bow, the target crossing). Writes weights/eval/servo/*.json and
# prints the markdown table (also saved as weights/eval/servo/table.md).
# Usage: [CASES="fog 120,sand 150"] bash tools/servo_table.sh [SEEDS (default "0 1")]
set -euo pipefail
cd "$(dirname "$0")/.."
seeds=${1:-"0 1"}
out=weights/eval/servo
mkdir -p "$out"
# The test command's feature set, so its build is reused.
cargo build --release --features ndarray,wgpu --example servo_sim >&2
# A private copy, so rebuilding the crate meanwhile cannot change the binary mid-table.
bin=$(mktemp -d)/servo_sim
cp "${CARGO_TARGET_DIR:-target}/release/examples/servo_sim" "$bin"
IFS=, read -ra cases <<< "${CASES:-fog 120,sand 150}"
for case in "${cases[@]}"; do
  set -- $case
  for dehaze in none dcp gan; do
    for seed in $seeds; do
      f=$out/$1-$2-$dehaze-$seed.json
      [ -s "$f" ] || "$bin" --weather "$1" --visibility "$2" --dehaze "$dehaze" --seed "$seed" --json "$f" >&2
    done
  done
done
python3 - "$out" "$seeds" <<'PY' | tee "$out/table.md"
import json, sys, glob, os
out, seeds = sys.argv[1], sys.argv[2].split()
rows = {}
for f in sorted(glob.glob(os.path.join(out, "*.json"))):
    r = json.load(open(f))
    if str(r["seed"]) not in seeds:
        continue
    rows.setdefault((r["weather"], r["visibility_m"], r["dehaze"]), []).append(r)
order = {"none": 0, "dcp": 1, "gan": 2}
print("| weather | visibility (m) | dehazer | reached | mean time to arrive (s) | detected fraction | lost events | mean dehaze + detect (ms/frame) |")
print("|---|---|---|---|---|---|---|---|")
for (w, v, d), rs in sorted(rows.items(), key=lambda kv: (kv[0][0], kv[0][1], order[kv[0][2]])):
    ok = [r for r in rs if r["reached"]]
    t = "%.1f" % (sum(r["time_s"] for r in ok) / len(ok)) if ok else "-"
    det = sum(r["detected_fraction"] for r in rs) / len(rs)
    lost = sum(r["lost_events"] for r in rs)
    ms = sum(r["mean_stage_ms"]["dehaze_ms"] + r["mean_stage_ms"]["detect_ms"] for r in rs) / len(rs)
    print(f"| {w} | {v:g} | {d} | {len(ok)}/{len(rs)} | {t} | {det:.2f} | {lost} | {ms:.0f} |")
PY
