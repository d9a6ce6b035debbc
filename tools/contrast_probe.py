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
  as the dehazer has them. `--window WxH` writes a window of each frame that holds its
  vessel, at a seeded random place, instead of the whole frame: every training step then sees
  the vessel.

Usage: python3 tools/contrast_probe.py OUT [--gain K] [--radius R] [--adapt S0,S1] [--crop WxH]
           (IMAGE... | --targets SET [--base DIR [--box-margin M]] [--window WxH [--seed S]])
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


def stretched(a, gain, radius, adapt=None):
    """The stretch of an HxWx3 array, unrounded. With `adapt` (S0, S1) the gain falls from
    `gain` where the grey level's local standard deviation (same box) is S0 or less to 1 (no
    stretch) where it is S1 or more: thick haze is lifted, a vessel already plain to see is
    left alone."""
    mean = box_mean(a, radius)
    if adapt:
        s0, s1 = adapt
        grey = a.mean(axis=2, keepdims=True)
        m = box_mean(grey, radius)
        sd = np.sqrt(np.maximum(box_mean(grey * grey, radius) - m * m, 0))
        gain = 1 + (gain - 1) * np.clip((s1 - sd) / (s1 - s0), 0, 1)
    return mean + gain * (box_mean(a, 1) - mean)


def stretch(img, gain, radius, adapt=None):
    """The stretched image, rounded to 8 bits."""
    return to_image(stretched(rgb(img), gain, radius, adapt))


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


def window_at(box, size, frame, rng):
    """A seeded window of `size` that holds the box (or as much of it as fits)."""
    (w, h), (fw, fh) = size, frame
    x1, y1, x2, y2 = box
    lo_x, hi_x = max(0, int(np.ceil(x2)) - w), min(int(x1), fw - w)
    lo_y, hi_y = max(0, int(np.ceil(y2)) - h), min(int(y1), fh - h)
    x0 = int(rng.integers(lo_x, hi_x + 1)) if lo_x <= hi_x else max(0, min(fw - w, int(x1)))
    y0 = int(rng.integers(lo_y, hi_y + 1)) if lo_y <= hi_y else max(0, min(fh - h, int(y1)))
    return x0, y0


def targets(out, pairs, gain, radius, base=None, box_margin=None, window=None, seed=0, adapt=None):
    """`OUT/Hazed/` = SET's hazy frames, `OUT/Clear/` = their stretch, or BASE's frames plus
    the stretch's detail, everywhere or around the vessel (PNG); with `window` (W, H), a window
    of each frame around its vessel instead of the whole frame. The boxes that SET records go
    to `OUT/boxes.csv`, moved with the windows."""
    for sub in ("Clear", "Hazed"):
        os.makedirs(os.path.join(out, sub), exist_ok=True)
    hazed = os.path.join(pairs, "Hazed")
    names = sorted(f for f in os.listdir(hazed) if f.endswith("_indoor_hazy.png"))
    if not names:
        raise SystemExit(f"{hazed}: no N_indoor_hazy.png frames (sim_dataset --png writes them)")
    has_boxes = os.path.exists(os.path.join(pairs, "boxes.csv"))
    if (box_margin or window) and not has_boxes:
        raise SystemExit(f"{pairs}: no boxes.csv (sim_dataset writes it)")
    boxes = read_boxes(pairs) if has_boxes else {}
    rng = np.random.default_rng(seed)
    rows = []
    for name in names:
        n = int(name.split("_")[0])
        box = boxes.get(n)
        a = rgb(Image.open(os.path.join(hazed, name)))
        t = stretched(a, gain, radius, adapt)
        if base:
            detail = t - a
            if box_margin:
                detail = detail * box_mask(a.shape[:2], box, box_margin) if box else 0
            t = rgb(Image.open(os.path.join(base, name))) + detail
        x0, y0 = 0, 0
        if window:
            if not box:
                continue
            x0, y0 = window_at(box, window, (a.shape[1], a.shape[0]), rng)
            a, t = (v[y0 : y0 + window[1], x0 : x0 + window[0]] for v in (a, t))
        if window:
            to_image(a).save(os.path.join(out, "Hazed", name))
        else:
            shutil.copy(os.path.join(hazed, name), os.path.join(out, "Hazed", name))
        to_image(t).save(os.path.join(out, "Clear", name.replace("_indoor_hazy", "_indoor_GT")))
        if box:
            x1, y1, x2, y2 = box
            rows.append(f"{n},{x1 - x0:.1f},{y1 - y0:.1f},{x2 - x0:.1f},{y2 - y0:.1f}\n")
    if has_boxes:
        with open(os.path.join(out, "boxes.csv"), "w") as f:
            f.write("n,x1,y1,x2,y2\n" + "".join(rows))
    print(f"{len(names) if not window else len(rows)} pairs in {out}")


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("out")
    p.add_argument("images", nargs="*")
    p.add_argument("--targets", metavar="SET", help="a pair set whose Hazed/ frames to stretch")
    p.add_argument("--base", metavar="DIR", help="with --targets: add the detail to these frames")
    p.add_argument("--box-margin", type=float, metavar="M", help="with --base: detail only here")
    p.add_argument("--window", metavar="WxH", help="with --targets: a window around the vessel")
    p.add_argument("--seed", type=int, default=0, help="of the windows' places")
    p.add_argument("--adapt", metavar="S0,S1", help="gain falling to 1 from local std S0 to S1")
    p.add_argument("--gain", type=float, default=8.0)
    p.add_argument("--radius", type=int, default=16)
    p.add_argument("--crop", default=None, help="keep the top-left WxH")
    args = p.parse_intermixed_args()
    adapt = tuple(float(v) for v in args.adapt.split(",")) if args.adapt else None
    if adapt and not 0 <= adapt[0] < adapt[1]:
        raise SystemExit(f"--adapt {args.adapt}: need 0 <= S0 < S1")
    if args.targets:
        window = tuple(int(v) for v in args.window.split("x")) if args.window else None
        return targets(
            args.out, args.targets, args.gain, args.radius, args.base, args.box_margin,
            window, args.seed, adapt,
        )
    os.makedirs(args.out, exist_ok=True)
    for path in args.images:
        img = Image.open(path)
        if args.crop:
            w, h = (int(v) for v in args.crop.split("x"))
            img = img.crop((0, 0, w, h))
        name = os.path.splitext(os.path.basename(path))[0]
        parent = os.path.basename(os.path.dirname(os.path.abspath(path)))
        stretch(img, args.gain, args.radius, adapt).save(os.path.join(args.out, f"{parent}-{name}.png"))


if __name__ == "__main__":
    main()
