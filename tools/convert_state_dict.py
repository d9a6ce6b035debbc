#!/usr/bin/env python3
"""Convert a PyTorch state_dict checkpoint (torch.save(model.state_dict(), "latest_model.pt"))
into a safetensors file under the same names, for usv-vision's dehazing models.

usage: convert_state_dict.py CHECKPOINT.pt OUT.safetensors
           [--family dehaze-generator|dehaze-discriminator] [--fp32] [--strip-prefix PREFIX]

Standard library only; nothing in the checkpoint is imported or executed. Accepts a bare
state_dict, a dict holding one under `state_dict`, `model`, `netG` or `netD`, or a whole pickled
nn.Module. DataParallel's `module.` prefix is stripped (or any --strip-prefix). fp16 tensors stay
fp16 unless --fp32; usv-vision casts on load.
"""
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from torch_pickle import TensorRef, collect, fail, load, state_dict, write_safetensors  # noqa: E402

FAMILIES = ("dehaze-generator", "dehaze-discriminator")


def find_state(obj):
    if isinstance(obj, dict) and obj and all(isinstance(v, TensorRef) or type(v).__name__ == "int"
                                             for v in obj.values()) and any(isinstance(v, TensorRef)
                                                                            for v in obj.values()):
        return obj
    if isinstance(obj, dict):
        for key in ("state_dict", "model", "netG", "netD", "generator", "discriminator"):
            if key in obj and obj[key] is not None:
                return find_state(obj[key])
    if hasattr(obj, "_modules"):
        return state_dict(obj)
    fail("no state_dict found: expected a name -> tensor dict, or one under 'state_dict' / 'model'")


def main(argv):
    opts, args, i = {}, [], 0
    while i < len(argv):
        a = argv[i]
        if a in ("--family", "--strip-prefix"):
            if i + 1 >= len(argv):
                fail(f"{a} needs a value")
            opts[a], i = argv[i + 1], i + 2
        elif a == "--fp32":
            opts[a], i = True, i + 1
        elif a.startswith("--"):
            fail(f"unknown option {a}")
        else:
            args, i = args + [a], i + 1
    if len(args) != 2:
        fail(__doc__.split("\n\n")[1])
    family = opts.get("--family", "dehaze-generator")
    if family not in FAMILIES:
        fail(f"--family must be one of {', '.join(FAMILIES)}")
    src, dst = args
    zf, prefix, obj = load(src)
    state = find_state(obj)
    strip = opts.get("--strip-prefix", "module.")
    state = {(k[len(strip):] if strip and k.startswith(strip) else k): v for k, v in state.items()}
    tensors = collect(zf, prefix, state, opts.get("--fp32", False))
    if not tensors:
        fail(f"{src}: the state_dict holds no tensors")
    write_safetensors(dst, tensors, {"format": "pt", "usv_vision.model": family,
                                     "usv_vision.source": os.path.basename(src)})
    print(f"{dst}: {len(tensors)} tensors ({family})")


if __name__ == "__main__":
    main(sys.argv[1:])
