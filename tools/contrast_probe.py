#!/usr/bin/env python3
"""Is the vessel still in a hazy frame? A probe, not a dehazer: it stretches each image's local
contrast (the 3x3 mean's offset from the (2R+1)^2 box mean, times K, added back to that mean)
and writes the result to OUT under the same name, for `detect --json` to score. A detection there
says the frame still carries the vessel, so a learned dehazer can recover it; none says the
haze (or the file's compression) has wiped it out.

Usage: python3 tools/contrast_probe.py OUT [--gain K] [--radius R] [--crop WxH] IMAGE...
(numpy and Pillow; `--crop 640x480` keeps the left panel of `servo_sim --frames` strips.)"""
import argparse
import os

import numpy as np
from PIL import Image


def box_mean(a, r):
    """The (2r+1)^2 box mean of an HxWxC array, edges reflected."""
    n = 2 * r + 1
    s = np.pad(a, ((r + 1, r), (r + 1, r), (0, 0)), mode="reflect").cumsum(0).cumsum(1)
    return (s[n:, n:] - s[:-n, n:] - s[n:, :-n] + s[:-n, :-n]) / (n * n)


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("out")
    p.add_argument("images", nargs="+")
    p.add_argument("--gain", type=float, default=8.0)
    p.add_argument("--radius", type=int, default=16)
    p.add_argument("--crop", default=None, help="keep the top-left WxH")
    args = p.parse_args()
    os.makedirs(args.out, exist_ok=True)
    for path in args.images:
        img = Image.open(path).convert("RGB")
        if args.crop:
            w, h = (int(v) for v in args.crop.split("x"))
            img = img.crop((0, 0, w, h))
        a = np.asarray(img).astype(np.float64)
        mean = box_mean(a, args.radius)
        out = np.clip(mean + args.gain * (box_mean(a, 1) - mean), 0, 255).round().astype(np.uint8)
        name = os.path.splitext(os.path.basename(path))[0]
        parent = os.path.basename(os.path.dirname(os.path.abspath(path)))
        Image.fromarray(out).save(os.path.join(args.out, f"{parent}-{name}.png"))


if __name__ == "__main__":
    main()
