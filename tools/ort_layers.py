"""ONNX Runtime's time per node of a model (its own profiler), to set beside `bench --layers`.

Runs the model RUNS times on one random input with ORT's profiling on (CPU provider, the
thread count given, all graph optimisations, as ../shared/peers/ort_bench.py), and prints
each node's median kernel time over the runs after the first two, the costliest first, with
its operator and input/output shapes; then the sum and the median whole run.

Usage: python3 tools/ort_layers.py MODEL.onnx H W [--runs 12] [--threads 2] [--top 60]
(needs onnxruntime and numpy).
"""

import collections
import json
import os
import statistics
import tempfile

import numpy as np
import onnxruntime as ort

from peer_layers import arguments


def main():
    a = arguments(__doc__)
    so = ort.SessionOptions()
    so.intra_op_num_threads = a.threads
    so.inter_op_num_threads = 1
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.enable_profiling = True
    so.profile_file_prefix = os.path.join(tempfile.mkdtemp(), "ort_layers")
    session = ort.InferenceSession(a.model, so, providers=["CPUExecutionProvider"])
    name = session.get_inputs()[0].name
    x = np.random.default_rng(0).random((1, 3, a.h, a.w), dtype=np.float32)
    for _ in range(a.runs):
        session.run(None, {name: x})
    with open(session.end_profiling()) as f:
        events = json.load(f)
    runs = [e["dur"] for e in events if e.get("name") == "model_run"][2:]
    nodes = collections.defaultdict(list)
    for e in events:
        if e.get("cat") == "Node" and e["name"].endswith("_kernel_time"):
            args = e["args"]
            shapes = lambda key: [list(t.values())[0] for t in args.get(key, [])]
            key = (e["name"][: -len("_kernel_time")], args.get("op_name"),
                   str(shapes("input_type_shape")), str(shapes("output_type_shape")))
            nodes[key].append(e["dur"])
    rows = sorted(((statistics.median(v[2:] or v), k) for k, v in nodes.items()), reverse=True)
    print(f"model={os.path.basename(a.model)} size={a.w}x{a.h} threads={a.threads} "
          f"runs={a.runs} run_median_ms={statistics.median(runs) / 1e3:.2f} "
          f"node_sum_ms={sum(r[0] for r in rows) / 1e3:.2f}")
    for us, (node, op, ins, outs) in rows[: a.top]:
        print(f"{us / 1e3:7.3f} ms {op:14s} {node[:48]:48s} {ins} -> {outs}")


if __name__ == "__main__":
    main()
