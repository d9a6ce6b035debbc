#!/usr/bin/env python3
"""Golden outputs of the reference YOLOv5 (the PyPI `yolov5` package, GPL: installed, never
copied) for the Rust parity tests. Run through tools/make_goldens.sh, which installs it.

usage: make_yolo_goldens.py YOLOV5S.pt DARKNET_DATA_DIR OUT_DIR

Writes into OUT_DIR (tests/fixtures/yolo):
  images/*.png         test images: real photos (Debian's darknet data, decoded by cv2 and
                       stored losslessly) and synthetic ones (grey, RGBA, 16-bit, odd sizes)
  detections.json      per image: cv2-decoded pixel hash, letterboxed-input hash and shape,
                       and detect.py's detections (640, auto letterbox, conf 0.25, iou 0.45)
  raw_s.json/.bin      yolov5s decoded head output for a deterministic 96x128 input
  custom6.pt           a small custom-class (6 vessel types) ultralytics checkpoint, fp16
  raw_custom6.json/.bin its decoded output for the same input
"""
import hashlib
import json
import os
import sys

import cv2
import numpy as np
import torch
from yolov5.models.common import DetectMultiBackend
from yolov5.models.yolo import DetectionModel
from yolov5.utils.augmentations import letterbox
from yolov5.utils.general import non_max_suppression, scale_boxes

torch.set_grad_enabled(False)
torch.manual_seed(0)

VESSELS = ["boat", "ship", "dhow", "yacht", "tugboat", "patrol_vessel"]


def pattern_input(c, h, w):
    """The deterministic test input the Rust tests rebuild: an integer hash scaled to [0, 1]."""
    ci, hi, wi = np.meshgrid(np.arange(c), np.arange(h), np.arange(w), indexing="ij")
    v = (ci.astype(np.uint64) * 7919 + hi.astype(np.uint64) * 104729 + wi.astype(np.uint64) * 31337)
    v = (v * np.uint64(2654435761)) % np.uint64(2 ** 32)
    return torch.from_numpy(((v >> np.uint64(24)).astype(np.float32) / np.float32(255.0))[None])


def write_raw(out_dir, name, model):
    x = pattern_input(3, 96, 128)
    y = model(x)[0].float().contiguous().numpy()
    y.astype("<f4").tofile(os.path.join(out_dir, f"{name}.bin"))
    with open(os.path.join(out_dir, f"{name}.json"), "w") as f:
        json.dump({"input": [1, 3, 96, 128], "shape": list(y.shape),
                   "min": float(y.min()), "max": float(y.max())}, f, indent=1)


def sha(a):
    return hashlib.sha256(np.ascontiguousarray(a).tobytes()).hexdigest()


def make_images(darknet, img_dir):
    os.makedirs(img_dir, exist_ok=True)
    rng = np.random.default_rng(7)
    files = []
    # Real photos, decoded once by cv2 and kept lossless so both sides see the same pixels.
    for name, width in [("dog", None), ("horses", 416), ("person", 360), ("kite", 480), ("giraffe", 300)]:
        im = cv2.imread(os.path.join(darknet, name + ".jpg"))
        if width:
            im = cv2.resize(im, (width, round(im.shape[0] * width / im.shape[1])), interpolation=cv2.INTER_AREA)
        path = os.path.join(img_dir, name + ".png")
        cv2.imwrite(path, im)
        files.append(path)
    dog = cv2.imread(os.path.join(darknet, "dog.jpg"))
    # Synthetic: a crop on noise at an odd size, grey, RGBA, 16-bit, and a tiny image.
    canvas = rng.integers(0, 256, (457, 123 * 3, 3), dtype=np.uint8)
    canvas[40:40 + 300, 20:20 + 330] = dog[100:400, 100:430]
    cv2.imwrite(os.path.join(img_dir, "synth_odd.png"), canvas)
    grey = cv2.cvtColor(cv2.resize(dog, (333, 250), interpolation=cv2.INTER_AREA), cv2.COLOR_BGR2GRAY)
    cv2.imwrite(os.path.join(img_dir, "synth_grey.png"), grey)
    rgba = cv2.cvtColor(cv2.resize(dog, (500, 375), interpolation=cv2.INTER_AREA), cv2.COLOR_BGR2BGRA)
    rgba[..., 3] = rng.integers(0, 256, rgba.shape[:2], dtype=np.uint8)
    cv2.imwrite(os.path.join(img_dir, "synth_rgba.png"), rgba)
    deep = cv2.resize(dog, (384, 288), interpolation=cv2.INTER_AREA).astype(np.uint16) * 257
    deep += rng.integers(0, 200, deep.shape, dtype=np.uint16)
    cv2.imwrite(os.path.join(img_dir, "synth_16bit.png"), deep)
    cv2.imwrite(os.path.join(img_dir, "synth_tiny.png"), rng.integers(0, 256, (9, 31, 3), dtype=np.uint8))
    files += [os.path.join(img_dir, n) for n in
              ("synth_odd.png", "synth_grey.png", "synth_rgba.png", "synth_16bit.png", "synth_tiny.png")]
    return files


def detect(model, path):
    """detect.py's path for one image, without its final `.round()` of the boxes."""
    im0 = cv2.imread(path)  # BGR, as LoadImages
    im = letterbox(im0, (640, 640), stride=32, auto=True)[0]
    boxed_rgb = im[..., ::-1]
    x = torch.from_numpy(np.ascontiguousarray(im.transpose((2, 0, 1))[::-1])).float()[None] / 255
    pred = model(x)
    det = non_max_suppression(pred, 0.25, 0.45, None, False, max_det=1000)[0]
    det[:, :4] = scale_boxes(x.shape[2:], det[:, :4], im0.shape)
    return {
        "image": os.path.basename(path),
        "width": im0.shape[1], "height": im0.shape[0],
        "rgb_sha256": sha(im0[..., ::-1]),
        "input_shape": [im.shape[0], im.shape[1]],
        "input_sha256": sha(boxed_rgb),
        "detections": [
            {"class_id": int(c), "confidence": float(p), "box": [float(v) for v in b]}
            for *b, p, c in det.tolist()
        ],
    }


def custom_checkpoint(out_dir):
    """A small 6-class model saved the way ultralytics' train.py saves one (whole model, fp16)."""
    cfg = {
        "nc": len(VESSELS), "depth_multiple": 0.33, "width_multiple": 0.125,
        "anchors": [[12, 10, 20, 24, 40, 18], [36, 60, 70, 40, 64, 110], [120, 80, 160, 200, 360, 300]],
        "backbone": [[-1, 1, "Conv", [64, 6, 2, 2]], [-1, 1, "Conv", [128, 3, 2]], [-1, 3, "C3", [128]],
                     [-1, 1, "Conv", [256, 3, 2]], [-1, 6, "C3", [256]], [-1, 1, "Conv", [512, 3, 2]],
                     [-1, 9, "C3", [512]], [-1, 1, "Conv", [1024, 3, 2]], [-1, 3, "C3", [1024]],
                     [-1, 1, "SPPF", [1024, 5]]],
        "head": [[-1, 1, "Conv", [512, 1, 1]], [-1, 1, "nn.Upsample", [None, 2, "nearest"]],
                 [[-1, 6], 1, "Concat", [1]], [-1, 3, "C3", [512, False]],
                 [-1, 1, "Conv", [256, 1, 1]], [-1, 1, "nn.Upsample", [None, 2, "nearest"]],
                 [[-1, 4], 1, "Concat", [1]], [-1, 3, "C3", [256, False]],
                 [-1, 1, "Conv", [256, 3, 2]], [[-1, 14], 1, "Concat", [1]], [-1, 3, "C3", [512, False]],
                 [-1, 1, "Conv", [512, 3, 2]], [[-1, 10], 1, "Concat", [1]], [-1, 3, "C3", [1024, False]],
                 [[17, 20, 23], 1, "Detect", ["nc", "anchors"]]],
    }
    model = DetectionModel(cfg, ch=3, nc=len(VESSELS))
    g = torch.Generator().manual_seed(1)
    for m in model.modules():  # spread BatchNorm statistics so they matter
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.copy_(torch.randn(m.num_features, generator=g) * 0.2)
            m.running_var.copy_(torch.rand(m.num_features, generator=g) * 1.5 + 0.25)
            m.weight.data.copy_(torch.rand(m.num_features, generator=g) + 0.5)
            m.bias.data.copy_(torch.randn(m.num_features, generator=g) * 0.1)
    model.names = VESSELS
    model.eval()
    model = model.half()
    path = os.path.join(out_dir, "custom6.pt")
    torch.save({"epoch": -1, "best_fitness": None, "model": model, "ema": None, "updates": None,
                "optimizer": None, "date": None}, path)
    # The reference for the test: the same fp16 weights in fp32, as DetectMultiBackend runs them.
    ref = DetectMultiBackend(path, device=torch.device("cpu"), fuse=False).model.float().eval()
    write_raw(out_dir, "raw_custom6", ref)


def main(pt, darknet, out_dir):
    os.makedirs(out_dir, exist_ok=True)
    model = DetectMultiBackend(pt, device=torch.device("cpu"), fuse=True)  # as detect.py
    unfused = DetectMultiBackend(pt, device=torch.device("cpu"), fuse=False).model.float().eval()
    write_raw(out_dir, "raw_s", unfused)
    files = make_images(darknet, os.path.join(out_dir, "images"))
    results = [detect(model, f) for f in files]
    with open(os.path.join(out_dir, "detections.json"), "w") as f:
        json.dump({"reference": "yolov5==7.0.14 detect.py pipeline", "conf": 0.25, "iou": 0.45,
                   "img_size": 640, "images": results}, f, indent=1)
    custom_checkpoint(out_dir)
    for r in results:
        print(r["image"], r["width"], r["height"], len(r["detections"]), "detections")


if __name__ == "__main__":
    main(*sys.argv[1:4])
