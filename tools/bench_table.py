#!/usr/bin/env python3
"""BENCHMARKS.md's table from the log of tools/bench.sh (standard library only).

Rows: model x backend x size -> median ms (the median of the alternating invocations'
medians), GFLOP/s, fraction of the peak of the multiply-add the row ran on (`of_peak`: the
peak measured by examples/bench in the same process, f32 FMA or bf16 pairs; for logs without
it, the mean `sgemm_peak_gflops` of tools/sgemm_peak.py), ratio to ONNX Runtime and to
OpenVINO bf16 measured in the same session, peak memory of the process."""
import re
import statistics
import sys
from collections import defaultdict

sgemm = []
ONNX_MODEL = {"yolov5s-640.onnx": "yolov5s", "dehaze-generator-zero-weights.onnx": "generator"}

ours, peers = defaultdict(list), defaultdict(list)
for line in open(sys.argv[1]):
    kv = dict(re.findall(r"(\w+)=([^\s]+)", line))
    if "sgemm_peak_gflops" in kv:
        sgemm.append(float(kv["sgemm_peak_gflops"]))
        continue
    if "median_ms" not in kv:
        continue
    words = line.split()
    if words[0] in ("ort", "openvino"):
        name, chw = words[1:3]
        c, h, w = chw.split("x")
        backend = "ONNX Runtime f32" if words[0] == "ort" else f"OpenVINO {words[3]}"
        peers[(ONNX_MODEL[name], f"{w}x{h}", backend)].append(
            (float(kv["median_ms"]), float(kv["process_peak_mib"])))
    else:
        unfused = kv.get("fused", "true") == "false" and kv["model"] != "discriminator"
        precision = kv.get("precision", "f32")
        backend = kv["device"] + ("" if precision == "f32" else f" {precision}")
        backend += " (checkpoint form, burn ops)" if unfused else ""
        ours[(kv["model"], kv["size"], backend)].append(
            (float(kv["median_ms"]), float(kv["gflop"]),
             float(kv.get("process_peak_mib", kv["peak_rss_mib"])), int(kv["runs"]),
             float(kv["peak_gflops"]) if "peak_gflops" in kv else None, kv.get("peak_unit", "")))

if sgemm:
    print(f"sgemm (numpy's BLAS) this session: " + ", ".join(f"{p:.0f}" for p in sgemm) + " GFLOP/s\n")


def median_ms(rows):
    return statistics.median(r[0] for r in rows)


print("| model | backend | size | median ms | GFLOP/s | of peak | vs ONNX Runtime f32 | vs OpenVINO bf16 | peak memory (MiB) | invocations x runs |")
print("|---|---|---|---|---|---|---|---|---|---|")
for (model, size) in sorted({(m, s) for (m, s, _) in ours} | {(m, s) for (m, s, _) in peers}):
    ort = peers.get((model, size, "ONNX Runtime f32"))
    ov = peers.get((model, size, "OpenVINO bf16"))

    def ratios(ms):
        return (f"{ms / median_ms(ort):.2f}x" if ort else "",
                f"{ms / median_ms(ov):.2f}x" if ov else "")

    for (m, s, backend), rows in sorted(peers.items()):
        if (m, s) == (model, size):
            ms = median_ms(rows)
            vs_ort, vs_ov = ratios(ms)
            print(f"| {m} | {backend} | {s} | {ms:.1f} | | | {vs_ort} | {vs_ov} | {max(r[1] for r in rows):.0f} | {len(rows)} invocations |")
    for (m, s, backend), rows in sorted(ours.items()):
        if (m, s) != (model, size):
            continue
        ms = median_ms(rows)
        gflops = rows[0][1] / (ms / 1e3)
        peaks = [r[4] for r in rows if r[4]]
        if peaks:
            of_peak = f"{gflops / statistics.median(peaks):.0%} ({rows[0][5]})"
        elif sgemm:
            of_peak = f"{gflops / statistics.mean(sgemm):.0%} (sgemm)"
        else:
            of_peak = ""
        vs_ort, vs_ov = ratios(ms)
        print(f"| {m} | {backend} | {s} | {ms:.1f} | {gflops:.1f} | {of_peak} | {vs_ort} | {vs_ov} | {max(r[2] for r in rows):.0f} | {len(rows)} x {rows[0][3]} |")
