#!/usr/bin/env python3
"""BENCHMARKS.md's table from the log of tools/bench.sh (standard library only).

Rows: model x backend x size -> median ms (the median of the alternating invocations'
medians), GFLOP/s, fraction of the sgemm peak (the mean of the `sgemm_peak_gflops` lines
tools/sgemm_peak.py logged in the same session; 305 GFLOP/s, this machine's usual figure, for
a log without them), ratio to ONNX Runtime measured in the same session, peak memory of the
process."""
import re
import statistics
import sys
from collections import defaultdict

SGEMM_PEAK = 305.0
peaks = []
ORT_MODEL = {"yolov5s-640.onnx": ("yolov5s", "640x640"),
             "dehaze-generator-zero-weights.onnx": ("generator", "512x384")}

ours, ort = defaultdict(list), defaultdict(list)
for line in open(sys.argv[1]):
    kv = dict(re.findall(r"(\w+)=([^\s]+)", line))
    if "sgemm_peak_gflops" in kv:
        peaks.append(float(kv["sgemm_peak_gflops"]))
        continue
    if "median_ms" not in kv:
        continue
    if line.startswith("ort "):
        name, chw = line.split()[1:3]
        model, size = ORT_MODEL[name]
        ort[(model, size)].append((float(kv["median_ms"]), float(kv["process_peak_mib"]), 10))
    else:
        unfused = kv.get("fused", "true") == "false" and kv["model"] != "discriminator"
        backend = kv["device"] + (" f16" if kv.get("precision") == "f16" else "")
        backend += " (checkpoint form, burn ops)" if unfused else ""
        ours[(kv["model"], kv["size"], backend)].append(
            (float(kv["median_ms"]), float(kv["gflops"]), float(kv["gflop"]), float(kv["process_peak_mib"]), int(kv["runs"])))

if peaks:
    SGEMM_PEAK = statistics.mean(peaks)
    print(f"sgemm peak this session: {SGEMM_PEAK:.0f} GFLOP/s (mean of {len(peaks)}: " + ", ".join(f"{p:.0f}" for p in peaks) + ")\n")
print("| model | backend | size | median ms | GFLOP/s | of sgemm peak | vs ONNX Runtime | peak memory (MiB) | invocations x runs |")
print("|---|---|---|---|---|---|---|---|---|")
for (model, size) in sorted({(m, s) for (m, s, _) in ours} | set(ort)):
    if (model, size) in ort:
        rows = ort[(model, size)]
        ms = statistics.median(r[0] for r in rows)
        print(f"| {model} | ONNX Runtime (CPU) | {size} | {ms:.1f} | | | 1.00x | {max(r[1] for r in rows):.0f} | {len(rows)} x 10 |")
    for (m, s, backend), rows in sorted(ours.items()):
        if (m, s) != (model, size):
            continue
        ms = statistics.median(r[0] for r in rows)
        gflops = rows[0][2] / (ms / 1e3)
        ratio = ""
        if (m, s) in ort:
            ratio = f"{ms / statistics.median(r[0] for r in ort[(m, s)]):.2f}x"
        print(f"| {m} | {backend} | {s} | {ms:.1f} | {gflops:.1f} | {gflops / SGEMM_PEAK:.0%} | {ratio} | {max(r[3] for r in rows):.0f} | {len(rows)} x {rows[0][4]} |")
