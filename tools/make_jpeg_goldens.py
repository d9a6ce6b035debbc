#!/usr/bin/env python3
"""Golden outputs of cv2.imread and the reference YOLOv5's detect.py on JPEG files, for the Rust
JPEG parity tests. Run through tools/make_goldens.sh, which installs the reference code.

usage: make_jpeg_goldens.py YOLOV5S.pt DARKNET_DATA_DIR OUT_DIR [DATASET_DIR]

Writes into OUT_DIR (tests/fixtures/jpeg):
  images/*.jpg      real photos as shipped (Debian's darknet data, with their EXIF) and JPEG
                    files cv2 encodes from them: every chroma subsampling, grey, progressive,
                    restart markers, odd sizes, low quality, and an EXIF orientation
  detections.json   per file: cv2.imread's pixel hash, the letterboxed input's, and detect.py's
                    detections, in the form of tests/fixtures/yolo/detections.json
  dataset.json      with DATASET_DIR (../shared/data/usv_dataset_train): the same for some of
                    the dataset's own hazy and clear frames, named relative to it (hashes and
                    detections only; the frames stay in shared/)
"""
import json
import os
import shutil
import struct
import sys

import cv2
import numpy as np
import torch
from yolov5.models.common import DetectMultiBackend

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from make_yolo_goldens import detect  # noqa: E402  (detect.py's path, shared with the PNG goldens)

torch.set_grad_enabled(False)

PHOTOS = ["dog", "horses", "person"]
# cv2's IMWRITE_JPEG_SAMPLING_FACTOR values: luma's horizontal and vertical factor per chroma's.
SUBSAMPLING = {"411": 0x411111, "420": 0x221111, "422": 0x211111, "440": 0x121111, "444": 0x111111}
DATASET_FRAMES = range(251, 259)


def exif_orientation(value):
    """An APP1 segment holding a big-endian TIFF with one entry: Orientation = value."""
    tiff = b"MM\x00\x2a" + struct.pack(">I", 8) + struct.pack(">H", 1)
    tiff += struct.pack(">HHIHH", 0x0112, 3, 1, value, 0) + struct.pack(">I", 0)
    body = b"Exif\x00\x00" + tiff
    return b"\xff\xe1" + struct.pack(">H", len(body) + 2) + body


def encode(im, params):
    ok, buf = cv2.imencode(".jpg", im, params)
    assert ok
    return buf.tobytes()


def make_images(darknet, img_dir):
    os.makedirs(img_dir, exist_ok=True)
    files = []
    for name in PHOTOS:
        dst = os.path.join(img_dir, name + ".jpg")
        shutil.copyfile(os.path.join(darknet, name + ".jpg"), dst)
        files.append(dst)
    dog = cv2.imread(os.path.join(darknet, "dog.jpg"))
    horses = cv2.imread(os.path.join(darknet, "horses.jpg"))
    small = cv2.resize(dog, (387, 291), interpolation=cv2.INTER_AREA)  # odd: partial MCUs
    synth = {}
    for tag, factor in SUBSAMPLING.items():
        synth[f"dog_{tag}"] = encode(small, [cv2.IMWRITE_JPEG_QUALITY, 90,
                                             cv2.IMWRITE_JPEG_SAMPLING_FACTOR, factor])
    synth["dog_grey"] = encode(cv2.cvtColor(small, cv2.COLOR_BGR2GRAY), [cv2.IMWRITE_JPEG_QUALITY, 90])
    synth["dog_progressive"] = encode(small, [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])
    synth["dog_restart"] = encode(small, [cv2.IMWRITE_JPEG_RST_INTERVAL, 3])
    synth["dog_q20"] = encode(small, [cv2.IMWRITE_JPEG_QUALITY, 20])
    synth["dog_tiny"] = encode(small[100:113, 150:171], [])
    plain = encode(cv2.resize(horses, (320, 213), interpolation=cv2.INTER_AREA), [])
    # EXIF orientation 6 (rotate 90 degrees clockwise to view), inserted after SOI.
    synth["horses_rotated"] = plain[:2] + exif_orientation(6) + plain[2:]
    for name, data in synth.items():
        path = os.path.join(img_dir, name + ".jpg")
        with open(path, "wb") as f:
            f.write(data)
        files.append(path)
    return files


def main(pt, darknet, out_dir, dataset=None):
    model = DetectMultiBackend(pt, device=torch.device("cpu"), fuse=True)  # as detect.py
    files = make_images(darknet, os.path.join(out_dir, "images"))
    header = {"reference": f"yolov5==7.0.14 detect.py pipeline, cv2 {cv2.__version__}",
              "conf": 0.25, "iou": 0.45, "img_size": 640}
    results = [detect(model, f) for f in files]
    with open(os.path.join(out_dir, "detections.json"), "w") as f:
        json.dump({**header, "images": results}, f, indent=1)
    for r in results:
        print(r["image"], r["width"], r["height"], len(r["detections"]), "detections")
    if dataset:
        frames = []
        for cond in ("Foggy", "Sand_Storm"):
            for kind, suffix in (("Hazed", "hazy"), ("Clear", "GT")):
                for n in DATASET_FRAMES:
                    rel = f"{cond}/{kind}/{n}_indoor_{suffix}.jpg"
                    r = detect(model, os.path.join(dataset, rel))
                    frames.append({**r, "image": rel})
                    print(rel, len(r["detections"]), "detections")
        with open(os.path.join(out_dir, "dataset.json"), "w") as f:
            json.dump({**header, "images": frames}, f, indent=1)


if __name__ == "__main__":
    main(*sys.argv[1:5])
