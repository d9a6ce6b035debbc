#!/usr/bin/env python3
"""The bf16 training bound of the gradient parity test (src/dehaze/gradient_parity.rs): how far
PyTorch's own CPU bf16 autocast puts each gradient of make_grad_goldens.py's cases from its f32
gradient, on the same seeded weights and inputs. A bf16 implementation is held to that error
against the committed f32 goldens. Run through tools/make_goldens.sh.

usage: make_bf16_grad_bounds.py OUT_DIR

Writes OUT_DIR/gradients-bf16.json: per case, per gradient (the names of gradients.json),
`bf16_vs_f32`, the relative error in the 2-norm of the autocast gradient against the f32 one.
"""
import json
import os
import sys

import torch

sys.path.insert(0, os.path.dirname(__file__))
import make_grad_goldens as G  # noqa: E402


def main(out):
    os.makedirs(out, exist_ok=True)
    nets = G.seeded_nets()
    cases = []
    for case, net, fn, inputs, prefixes in G.CASES:
        _, f32 = G.gradients(case, nets[net], fn, inputs, prefixes, torch.float32)
        _, bf16 = G.gradients(case, nets[net], fn, inputs, prefixes, torch.float32, bf16_autocast=True)
        bounds = {}
        for name, g in f32.items():
            g, a = g.detach().double(), bf16[name].detach().double()
            bounds[name] = float((a - g).norm() / g.norm().clamp_min(1e-300))
        cases.append({"case": case, "bf16_vs_f32": bounds})
        print(f"{case}: PyTorch's bf16 autocast against its f32, {min(bounds.values()):.2e} to "
              f"{max(bounds.values()):.2e}")
    with open(os.path.join(out, "gradients-bf16.json"), "w") as f:
        json.dump({"reference": f"PyTorch {torch.__version__} CPU bf16 autocast against its f32, "
                                "tools/make_grad_goldens.py's cases and seeded weights",
                   "cases": cases}, f, indent=1)


if __name__ == "__main__":
    main(sys.argv[1])
