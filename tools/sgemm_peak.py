#!/usr/bin/env python3
"""The machine's sgemm rate now: numpy's BLAS (OpenBLAS in the PyPI wheels) on 4096x4096 f32
matrices, the median of seven products after one warm-up, on THREADS threads (argv[1], default 2).

Prints `sgemm_peak_gflops=<g>`: tools/bench.sh logs it at its start and end, and
tools/bench_table.py takes the fraction of the peak against their mean, since the shared
machine's speed moves with its neighbours' load."""
import os
import sys

threads = sys.argv[1] if len(sys.argv) > 1 else "2"
for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[var] = threads

import statistics  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

n = 4096
rng = np.random.default_rng(0)
a = rng.random((n, n), dtype=np.float32)
b = rng.random((n, n), dtype=np.float32)
c = a @ b
times = []
for _ in range(7):
    t = time.perf_counter()
    c = a @ b
    times.append(time.perf_counter() - t)
assert np.isfinite(c).all()
print(f"sgemm_peak_gflops={2 * n**3 / statistics.median(times) / 1e9:.1f} threads={threads}")
