#!/usr/bin/env python3
"""A local-contrast stretch: the 3x3 mean's offset from the (2R+1)^2 box mean, times K, added
back to that mean. Two uses:

- A probe. `contrast_probe.py OUT IMAGE...` writes each image's stretch to OUT under the same
  name, for `detect --json` to score. A detection there says the hazy frame still carries the
  vessel, so a learned dehazer can recover it; none says the haze (or the file's compression)
  has wiped it out.
- Targets. `contrast_probe.py OUT --targets SET` copies a pair set's `Hazed/` frames to
  `OUT/Hazed/` and writes their stretch as `OUT/Clear/`: pairs that teach a generator the stretch,
  which in the simulator's thick fog lets the closed loop find a dhow the plain detector misses.
  With `--base DIR` (a dehazer's outputs of those frames, under the same names) the target is
  the base plus the stretch's detail (stretch minus input): the dehazer's frame, sharpened as
  the stretch sharpens the hazy one. `--box-margin M` adds that detail only around the
  vessel's box (SET/boxes.csv, from sim_dataset), widened by M px on each side and feathered
  over M px: the rest of the target is the base alone, so sky, sea and camera noise are left
  as the dehazer has them.

Usage: python3 tools/contrast_probe.py OUT [--gain K] [--radius R] [--crop WxH]
           (IMAGE... | --targets SET [--base DIR [--box-margin M]])
(numpy and Pillow; `--crop 640x480` keeps the left panel of `servo_sim --frames` strips.)"""
import argparse
import os
import shutil

import numpy as np
from PIL import Image


def box_mean(a, r):
    """The (2r+1)^2 box mean of an HxWxC array, edges reflected."""
    n = 2 * r + 1
    s = np.pad(a, ((r + 1, r), (r + 1, r), (0, 0)), mode="reflect").cumsum(0).cumsum(1)
    return (s[n:, n:] - s[:-n, n:] - s[n:, :-n] + s[:-n, :-n]) / (n * n)


def rgb(img):
    return np.asarray(img.convert("RGB")).astype(np.float64)


def to_image(a):
    return Image.fromarray(np.clip(a, 0, 255).round().astype(np.uint8))


def stretched(a, gain, radius):
    """The stretch of an HxWx3 array, unrounded."""
    mean = box_mean(a, radius)
    return mean + gain * (box_mean(a, 1) - mean)


def stretch(img, gain, radius):
    """The stretched image, rounded to 8 bits."""
    return to_image(stretched(rgb(img), gain, radius))


def read_boxes(pairs):
    """Frame number -> (x1, y1, x2, y2) from SET/boxes.csv."""
    boxes = {}
    with open(os.path.join(pairs, "boxes.csv")) as f:
        next(f)
        for line in f:
            if line.strip():
                n, *box = line.split(",")
                boxes[int(n)] = tuple(float(v) for v in box)
    return boxes


def box_mask(shape, box, margin):
    """1 inside the box widened by `margin`, falling to 0 over the next `margin` px."""
    h, w = shape
    x1, y1, x2, y2 = box
    ys, xs = np.mgrid[0:h, 0:w] + 0.5
    dx = np.maximum(np.maximum(x1 - margin - xs, xs - x2 - margin), 0)
    dy = np.maximum(np.maximum(y1 - margin - ys, ys - y2 - margin), 0)
    return np.clip(1 - np.hypot(dx, dy) / margin, 0, 1)[..., None]


def targets(out, pairs, gain, radius, base=None, box_margin=None):
    """`OUT/Hazed/` = SET's hazy frames, `OUT/Clear/` = their stretch, or BASE's frames plus
    the stretch's detail, everywhere or around the vessel (PNG)."""
    for sub in ("Clear", "Hazed"):
        os.makedirs(os.path.join(out, sub), exist_ok=True)
    hazed = os.path.join(pairs, "Hazed")
    names = sorted(f for f in os.listdir(hazed) if f.endswith("_indoor_hazy.png"))
    if not names:
        raise SystemExit(f"{hazed}: no N_indoor_hazy.png frames (sim_dataset --png writes them)")
    boxes = read_boxes(pairs) if box_margin else {}
    for name in names:
        shutil.copy(os.path.join(hazed, name), os.path.join(out, "Hazed", name))
        target = name.replace("_indoor_hazy", "_indoor_GT")
        a = rgb(Image.open(os.path.join(hazed, name)))
        t = stretched(a, gain, radius)
        if base:
            detail = t - a
            if box_margin:
                box = boxes.get(int(name.split("_")[0]))
                detail = detail * box_mask(a.shape[:2], box, box_margin) if box else 0
            t = rgb(Image.open(os.path.join(base, name))) + detail
        to_image(t).save(os.path.join(out, "Clear", target))
    print(f"{len(names)} pairs in {out}")


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("out")
    p.add_argument("images", nargs="*")
    p.add_argument("--targets", metavar="SET", help="a pair set whose Hazed/ frames to stretch")
    p.add_argument("--base", metavar="DIR", help="with --targets: add the detail to these frames")
    p.add_argument("--box-margin", type=float, metavar="M", help="with --base: detail only here")
    p.add_argument("--gain", type=float, default=8.0)
    p.add_argument("--radius", type=int, default=16)
    p.add_argument("--crop", default=None, help="keep the top-left WxH")
    args = p.parse_intermixed_args()
    if args.targets:
        return targets(args.out, args.targets, args.gain, args.radius, args.base, args.box_margin)
    os.makedirs(args.out, exist_ok=True)
    for path in args.images:
        img = Image.open(path)
        if args.crop:
            w, h = (int(v) for v in args.crop.split("x"))
            img = img.crop((0, 0, w, h))
        name = os.path.splitext(os.path.basename(path))[0]
        parent = os.path.basename(os.path.dirname(os.path.abspath(path)))
        stretch(img, args.gain, args.radius).save(os.path.join(args.out, f"{parent}-{name}.png"))


if __name__ == "__main__":
    main()
