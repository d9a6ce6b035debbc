#!/usr/bin/env python3
"""Writes the starting corpora of the cargo-fuzz targets to tests/fixtures/fuzz/<target>/
(standard library only). The regression test replays every file there, so inputs that found
bugs are added beside these and stay tested."""
import json
import os
import random
import struct
import zlib

ROOT = os.path.join(os.path.dirname(__file__), "..", "tests", "fixtures", "fuzz")


def put(target, name, data):
    d = os.path.join(ROOT, target)
    os.makedirs(d, exist_ok=True)
    with open(os.path.join(d, name), "wb") as f:
        f.write(data)


def safetensors(tensors, metadata=None):
    header, blobs, off = {}, b"", 0
    for name, (dtype, shape, data) in tensors.items():
        header[name] = {"dtype": dtype, "shape": shape, "data_offsets": [off, off + len(data)]}
        blobs += data
        off += len(data)
    if metadata:
        header["__metadata__"] = metadata
    h = json.dumps(header).encode()
    h += b" " * (-len(h) % 8)
    return struct.pack("<Q", len(h)) + h + blobs


def f32(n, seed=0):
    r = random.Random(seed)
    return struct.pack("<%df" % n, *[r.uniform(-1, 1) for _ in range(n)])


def png(w, h, rgb):
    def chunk(kind, body):
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))
    raw = b"".join(b"\0" + bytes(rgb[y * w * 3:(y + 1) * w * 3]) for y in range(h))
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b""))


config = {"depth_multiple": 0.33, "width_multiple": 0.125, "nc": 1,
          "anchors": [[10, 13, 16, 30, 33, 23], [30, 61, 62, 45, 59, 119], [116, 90, 156, 198, 373, 326]]}
put("weights", "yolo_partial.safetensors", safetensors(
    {"model.0.conv.weight": ("F32", [8, 3, 6, 6], f32(8 * 3 * 36)),
     "model.24.m.0.weight": ("F32", [18, 32, 1, 1], f32(18 * 32, 1)),
     "model.24.anchors": ("F32", [3, 3, 2], f32(18, 2))},
    {"usv_vision.model": "yolov5", "usv_vision.config": json.dumps(config), "usv_vision.names": json.dumps(["boat"])}))
put("weights", "yolo_huge_config.safetensors", safetensors(
    {"model.0.conv.weight": ("F16", [8, 3, 6, 6], b"\0\x3c" * (8 * 3 * 36))},
    {"usv_vision.model": "yolov5", "usv_vision.config": json.dumps(dict(config, width_multiple=16.0, nc=100000))}))
put("weights", "generator_tag.safetensors", safetensors(
    {"conv0.weight": ("BF16", [64, 3, 7, 7], b"\x80\x3f" * (64 * 3 * 49))}, {"usv_vision.model": "dehaze-generator"}))
put("weights", "discriminator_f64.safetensors", safetensors(
    {"main.0.weight": ("F64", [2, 2], struct.pack("<4d", 1, 2, 3, float("nan")))}))
# A header that claims a 40 GB tensor backed by 8 bytes.
h = json.dumps({"model.0.conv.weight": {"dtype": "F32", "shape": [100000, 100000],
                                         "data_offsets": [0, 40000000000]}}).encode()
put("weights", "huge_claim.safetensors", struct.pack("<Q", len(h)) + h + b"\0" * 8)
put("weights", "int_dtype.safetensors", safetensors({"model.0.conv.weight": ("I64", [1], b"\0" * 8)}))

r = random.Random(7)
put("letterbox", "png_rgb", b"\x01" + png(5, 3, [r.randrange(256) for _ in range(45)]))
for mode in range(0, 14, 2):
    put("letterbox", "raw_mode%d" % mode, bytes([mode, 40, 17]) + bytes(r.randrange(256) for _ in range(64)))
put("letterbox", "stride_zero_auto", bytes([0, 10, 10]) + b"\x80\x02\x80\x02\x01\x01\x00\x72")

for i in range(3):
    put("nms", "rows%d" % i, bytes(r.randrange(256) for _ in range(300 + 100 * i)))
put("nms", "all_nan", bytes([6, 0, 0, 10, 0, 0, 0, 0]) + b"\0" * 200)

for i in range(3):
    put("servo", "ops%d" % i, bytes(r.randrange(256) for _ in range(400)))
# Observe a box, then step with every kind of time step.
put("servo", "observe_then_steps", bytes([4, 80, 80, 80, 80, 4, 0, 0, 4, 0, 0, 0, 1, 0, 8, 1, 5, 5, 5,
                                          0, 1, 0, 0x80, 0x02, 0xe0, 0x01]) + bytes([1, 3, 3, 4, 20, 0]) * 20)
