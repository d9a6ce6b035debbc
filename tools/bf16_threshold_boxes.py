#!/usr/bin/env python3
"""How far OpenVINO's own bf16 moves the detections that sit at detect.py's threshold.

Issue #18 asks bf16 for the same count of detections as detect.py's f32. Two of them, class 63 on
the foggy and the sandstorm frame 255 of the held-out set (tests/fixtures/jpeg/dataset.json), lie
0.001 and 0.003 above the 0.25 threshold. This runs the peers' yolov5s ONNX model on those frames
in ONNX Runtime f32, OpenVINO f32 and OpenVINO bf16 and prints, for each, the largest class-63
confidence (objectness x class score) among the rows whose box overlaps detect.py's by IoU > 0.8.
The model's grid is fixed at 640x640, so the frames are letterboxed to 640x640, not to detect.py's
480x640: compare the runtimes with each other, not with detect.py's figure.

usage: python3 tools/bf16_threshold_boxes.py   (from the repository, ../shared beside it;
needs numpy, onnxruntime, openvino and opencv-python-headless)
"""
import json

import cv2
import numpy as np
import onnxruntime as ort
import openvino as ov

SHARED = "../shared"
MODEL = f"{SHARED}/peers/yolov5s-640.onnx"
SIZE = 640


def letterbox(img):
    """ultralytics' letterbox without `auto`: scaled to fit, padded with 114 to SIZE x SIZE."""
    h, w = img.shape[:2]
    r = min(SIZE / h, SIZE / w)
    nh, nw = round(h * r), round(w * r)
    img = cv2.resize(img, (nw, nh), interpolation=cv2.INTER_LINEAR)
    top, left = (SIZE - nh) / 2, (SIZE - nw) / 2
    t, b = int(round(top - 0.1)), int(round(top + 0.1))
    l, rr = int(round(left - 0.1)), int(round(left + 0.1))
    img = cv2.copyMakeBorder(img, t, b, l, rr, cv2.BORDER_CONSTANT, value=(114, 114, 114))
    return img, r, (l, t)


def best_class_conf(rows, box, cls):
    xy = np.stack([rows[:, 0] - rows[:, 2] / 2, rows[:, 1] - rows[:, 3] / 2,
                   rows[:, 0] + rows[:, 2] / 2, rows[:, 1] + rows[:, 3] / 2], 1)
    iw = np.clip(np.minimum(xy[:, 2], box[2]) - np.maximum(xy[:, 0], box[0]), 0, None)
    ih = np.clip(np.minimum(xy[:, 3], box[3]) - np.maximum(xy[:, 1], box[1]), 0, None)
    inter = iw * ih
    union = (xy[:, 2] - xy[:, 0]) * (xy[:, 3] - xy[:, 1]) + (box[2] - box[0]) * (box[3] - box[1]) - inter
    conf = rows[:, 4] * rows[:, 5 + cls]
    return conf[inter / union > 0.8].max()


def main():
    golden = json.load(open("tests/fixtures/jpeg/dataset.json"))
    core = ov.Core()
    runtimes = {}
    so = ort.SessionOptions()
    so.intra_op_num_threads = 2
    session = ort.InferenceSession(MODEL, so)
    runtimes["onnxruntime f32"] = lambda x: session.run(None, {session.get_inputs()[0].name: x})[0]
    for precision in ["f32", "bf16"]:
        compiled = core.compile_model(core.read_model(MODEL), "CPU",
                                      {"INFERENCE_PRECISION_HINT": precision, "INFERENCE_NUM_THREADS": 2})
        runtimes[f"openvino {precision}"] = lambda x, c=compiled: c({0: x})[c.outputs[0]]
    for entry in golden["images"]:
        for det in entry["detections"]:
            if det["confidence"] - golden["conf"] > 0.01:
                continue
            bgr = cv2.imread(f"{SHARED}/data/usv_dataset_train/{entry['image']}")
            img, r, (l, t) = letterbox(bgr)
            x = np.ascontiguousarray(img[:, :, ::-1].transpose(2, 0, 1))[None].astype(np.float32) / 255
            box = np.array(det["box"]) * r + [l, t, l, t]
            print(f"{entry['image']} class {det['class_id']}: detect.py {det['confidence']:.4f} (480x640)")
            for name, run in runtimes.items():
                conf = best_class_conf(run(x)[0], box, det["class_id"])
                print(f"  {name:16s} {conf:.4f} (640x640)")


if __name__ == "__main__":
    main()
