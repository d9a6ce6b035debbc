#!/usr/bin/env python3
"""Gradient goldens for the training parity test (src/dehaze/gradient_parity.rs): PyTorch's
gradients through every kind of layer of the generator and the discriminator, in training mode
(BatchNorm on the batch's statistics), with the seeded weights of dehaze_reference.py, so no
weights are committed. Run through tools/make_goldens.sh.

usage: make_grad_goldens.py OUT_DIR

Each case runs one part of a net on seeded inputs and backpropagates `sum(y * r)`: the inputs
and `r` are `2 u - 1` with `u = dehaze_reference.uniform("CASE.NAME", n)` (`NAME` the input's
name, or `r`), numbers that both sides draw exactly and that hold no exact repeats (a max pool
over the tests' periodic pattern meets ties, where any two implementations may route a
gradient differently). The parts: the
generator's stem (conv0, ReLU, max pool), the first two layers of its first dense block (norms,
ReLUs, 1x1 and 3x3 convolutions, the growing concatenation), its first DenseNet transition, its
decoder from the half-resolution stage on (residual blocks, a bottleneck block, a transposed 1x1
transition with nearest upsampling, the input's average pools concatenated, the refinement
convolutions with bias, LeakyReLU, tanh) and the whole PatchGAN discriminator. A whole
generator is not a case: at batch 1 with BatchNorm in training mode its gradients are so
ill-conditioned that PyTorch's own f32 gradients lie 1e-3 (median over its tensors) from its f64
ones, so no f32 implementation can match another to 1e-4 there; every layer kind it has is in
the cases above.

Writes OUT_DIR/gradients.bin (little-endian f32, PyTorch's f32 gradients one after another) and
OUT_DIR/gradients.json: per case its inputs' shapes and, per gradient, the PyTorch name (or
`input:NAME`), shape, offset into the .bin, and PyTorch's own f32 error against its f64
gradient (relative, in the 2-norm), the floor any f32 implementation works against.
"""
import json
import os
import sys

import numpy as np
import torch
import torch.nn.functional as F

sys.path.insert(0, os.path.dirname(__file__))
import dehaze_reference as R  # noqa: E402

# The discriminator's largest weights (blocks 2 and 3, conv6: 1.2 M values) are left out of
# the file; their kinds of layer are the ones of the recorded block 0 and PatchGAN head.
LEFT_OUT = {"main.3.main.0.weight", "main.4.main.0.weight", "main.5.main.0.weight", "main.6.weight"}


def stem(g, x):
    return g.pool0(g.relu0(g.conv0(x)))


def two_dense_layers(g, x):
    features = [x]
    for layer in (g.dense_block1.denselayer1, g.dense_block1.denselayer2):
        features.append(layer(features))
    return torch.cat(features, 1)


def transition(g, x):
    return g.trans_block1(x)


def decoder_from_half(g, f, x):
    """`Generator::forward_tail(Tail::Half, f, x)`."""
    x72 = g.res72(g.res71(torch.cat([f, F.avg_pool2d(x, 2)], 1)))
    x8 = g.trans_block8(g.dense_block8(x72))
    y = F.leaky_relu(g.conv_refin(torch.cat([x8, x], 1)), 0.2)
    return torch.tanh(g.refout(y))


def discriminator(d, x):
    return d(x)


# (case, net, function, inputs (name, C, H, W), prefixes of the parameters it trains)
CASES = [
    ("stem", "generator", stem, [("x", 3, 32, 48)], ["conv0."]),
    ("two_dense_layers", "generator", two_dense_layers, [("x", 64, 8, 12)],
     ["dense_block1.denselayer1.", "dense_block1.denselayer2."]),
    ("transition", "generator", transition, [("x", 256, 8, 12)], ["trans_block1."]),
    ("decoder_from_half", "generator", decoder_from_half, [("features", 32, 16, 24), ("x", 3, 32, 48)],
     ["res71.", "res72.", "dense_block8.", "trans_block8.", "conv_refin.", "refout."]),
    ("discriminator", "discriminator", discriminator, [("x", 3, 96, 128)], ["main."]),
]


def seeded_input(name, shape):
    """`2 u - 1` over `shape` from the seeded stream `name`, rounded to f32."""
    n = int(np.prod(shape))
    return torch.from_numpy((2 * R.uniform(name, n) - 1).astype(np.float32).reshape(shape))


def gradients(case, net, fn, inputs, prefixes, dtype, bf16_autocast=False):
    """Gradients of sum(fn(net, *inputs) * r) by name, in `dtype` (f32 parameters and inputs
    under PyTorch's CPU bf16 autocast with `bf16_autocast`)."""
    net = net.to(dtype)
    net.zero_grad(set_to_none=True)
    xs = [seeded_input(f"{case}.{name}", (1, c, h, w)).to(dtype).requires_grad_() for name, c, h, w in inputs]
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16_autocast):
        y = fn(net, *xs)
    r = seeded_input(f"{case}.r", tuple(y.shape)).to(dtype)
    (y.to(dtype) * r).sum().backward()
    out = {f"input:{name}": x.grad for (name, *_), x in zip(inputs, xs)}
    for name, p in net.named_parameters():
        if any(name.startswith(pre) for pre in prefixes) and p.grad is not None and name not in LEFT_OUT:
            out[name] = p.grad
    return list(y.shape), out


def seeded_nets():
    """The generator and the discriminator with dehaze_reference.py's seeded weights, in
    training mode, by the cases' net names."""
    torch.manual_seed(0)
    return {"generator": R.seed_model(R.Generator()).train(),
            "discriminator": R.seed_model(R.Discriminator()).train()}


def main(out):
    os.makedirs(out, exist_ok=True)
    nets = seeded_nets()
    blob, cases = [], []
    offset = 0
    for case, net, fn, inputs, prefixes in CASES:
        _, exact = gradients(case, nets[net], fn, inputs, prefixes, torch.float64)
        shape, got = gradients(case, nets[net], fn, inputs, prefixes, torch.float32)
        tensors = []
        for name, g in got.items():
            g = g.detach().contiguous()
            e = exact[name].detach()
            floor = float((g.double() - e).norm() / e.norm().clamp_min(1e-300))
            values = g.numpy().astype("<f4").ravel()
            tensors.append({"name": name, "shape": list(g.shape), "offset": offset, "f32_vs_f64": floor})
            blob.append(values)
            offset += values.size
        cases.append({"case": case, "net": net, "inputs": [[n, c, h, w] for n, c, h, w in inputs],
                      "output": shape, "tensors": tensors})
        worst = max(t["f32_vs_f64"] for t in tensors)
        print(f"{case}: {len(tensors)} gradients, PyTorch f32 against f64 at most {worst:.2e}")
    np.concatenate(blob).tofile(os.path.join(out, "gradients.bin"))
    with open(os.path.join(out, "gradients.json"), "w") as f:
        json.dump({"reference": f"PyTorch {torch.__version__}, tools/dehaze_reference.py, seeded weights",
                   "loss": "sum(y * r); the inputs and r are 2 u - 1, u = uniform('CASE.NAME' or 'CASE.r', n)",
                   "cases": cases}, f, indent=1)


if __name__ == "__main__":
    main(sys.argv[1])
