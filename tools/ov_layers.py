"""OpenVINO's time per node of a model (its own performance counters), to set beside
`bench --layers` and `tools/ort_layers.py`.

Compiles the model as ../shared/peers/ov_bench.py does (CPU, the thread count and precision
given, the latency hint) with the performance counters on, runs it RUNS times on fresh random
inputs, and prints each executed node's median time over the runs after the first two, the
costliest first: its type, the kernel OpenVINO ran (`exec`, e.g. `jit_avx512_core_bf16_1x1`),
its name and, for a convolution, `c_in->c_out kKxK sS @HxW` as `bench --layers` names a layer;
then the sum and the median whole run.

Usage: python3 tools/ov_layers.py MODEL.onnx H W [--runs 12] [--threads 2] [--precision bf16]
[--top 60] (needs openvino and numpy).
"""

import collections
import statistics
import time

import numpy as np
import openvino as ov

from peer_layers import arguments


def conv_shapes(model):
    """`c_in->c_out kKxK sS @HxW` of each convolution of the (reshaped) model, by name."""
    shapes = {}
    for op in model.get_ops():
        if op.get_type_name() != "Convolution":
            continue
        x = op.input(0).get_partial_shape().to_shape()
        w = op.input(1).get_partial_shape().to_shape()
        stride = op.get_attributes().get("strides", [1, 1])[0]
        shapes[op.get_friendly_name()] = f"{w[1]}->{w[0]} k{w[2]}x{w[3]} s{stride} @{x[2]}x{x[3]}"
    return shapes


def main():
    a = arguments(__doc__, precision=True)
    core = ov.Core()
    model = core.read_model(a.model)
    model.reshape({model.inputs[0].get_any_name(): [1, 3, a.h, a.w]})
    shapes = conv_shapes(model)
    cfg = {
        "INFERENCE_PRECISION_HINT": a.precision,
        "PERFORMANCE_HINT": "LATENCY",
        "INFERENCE_NUM_THREADS": a.threads,
        "PERF_COUNT": True,
    }
    req = core.compile_model(model, "CPU", cfg).create_infer_request()
    rng = np.random.default_rng(0)
    nodes = collections.defaultdict(list)
    runs = []
    for i in range(a.runs):
        x = rng.random((1, 3, a.h, a.w), dtype=np.float32)
        t = time.perf_counter()
        req.infer({0: x})
        runs.append(time.perf_counter() - t)
        if i < 2:
            continue
        for p in req.get_profiling_info():
            if p.status == p.Status.EXECUTED:
                nodes[(p.node_name, p.node_type, p.exec_type)].append(p.real_time.total_seconds())
    rows = sorted(((statistics.median(v), k) for k, v in nodes.items()), reverse=True)
    run_ms = statistics.median(runs[2:]) * 1e3
    print(f"model={a.model.split('/')[-1]} size={a.w}x{a.h} threads={a.threads} "
          f"precision={a.precision} runs={a.runs} run_median_ms={run_ms:.2f} "
          f"node_sum_ms={sum(r[0] for r in rows) * 1e3:.2f}")
    for s, (name, kind, exec_type) in rows[: a.top]:
        layer = shapes.get(name, "")
        print(f"{s * 1e3:7.3f} ms {kind:14s} {exec_type:34s} {layer:28s} {name[:48]}")


if __name__ == "__main__":
    main()
