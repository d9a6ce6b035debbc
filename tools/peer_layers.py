"""The command line `tools/ort_layers.py` and `tools/ov_layers.py` share: a peer's per-node
profile of MODEL.onnx at H x W, to set beside `bench --layers`."""

import argparse


def arguments(doc, precision=False):
    """The parsed arguments: model, h, w, --runs, --threads, --top (and --precision)."""
    ap = argparse.ArgumentParser(description=doc.splitlines()[0])
    ap.add_argument("model")
    ap.add_argument("h", type=int)
    ap.add_argument("w", type=int)
    ap.add_argument("--runs", type=int, default=12)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--top", type=int, default=60)
    if precision:
        ap.add_argument("--precision", choices=["f32", "bf16"], default="bf16")
    a = ap.parse_args()
    if a.runs < 3:
        ap.error("--runs must be at least 3: the first two are warm-ups, not counted")
    return a
