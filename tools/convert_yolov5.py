#!/usr/bin/env python3
"""Convert an ultralytics YOLOv5 checkpoint (.pt) into the safetensors file usv-vision loads.

usage: convert_yolov5.py CHECKPOINT.pt OUT.safetensors [--fp32]

An ultralytics .pt is a torch.save'd dict whose `model` (or `ema`) entry is a whole pickled
DetectionModel. This tool needs only the Python standard library: it walks the pickle with
stand-in classes (nothing from the checkpoint is imported or executed), collects the
state_dict tensors from the zip's storages, and writes them unchanged (fp16 stays fp16 unless
--fp32) under their PyTorch names, with the model config and class names in the metadata:
  usv_vision.model  = "yolov5"
  usv_vision.config = {"depth_multiple", "width_multiple", "nc", "anchors"}  (JSON)
  usv_vision.names  = ["person", ...]                                          (JSON)
The output is written to a temporary file and renamed into place only when complete.
"""
import json
import os
import struct
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from torch_pickle import collect, fail, load, state_dict, write_safetensors  # noqa: E402


def main(argv):
    args = [a for a in argv if not a.startswith("--")]
    if len(args) != 2:
        fail(__doc__.split("\n\n")[1])
    src, dst = args
    fp32 = "--fp32" in argv
    zf, prefix, ckpt = load(src)
    model = ckpt.get("ema") or ckpt.get("model") if isinstance(ckpt, dict) else ckpt
    if model is None or not hasattr(model, "_modules"):
        fail(f"{src}: no pickled model under 'model' or 'ema'")
    yaml = getattr(model, "yaml", None)
    if not isinstance(yaml, dict):
        fail(f"{src}: the model has no yaml config: not an ultralytics YOLOv5 DetectionModel")
    head = yaml.get("head") or []
    if not head or head[-1][2] != "Detect" or len(head[-1][0]) != 3:
        fail(f"{src}: not a P5 detection model (last layer {head[-1] if head else None})")
    if any(layer[2] == "Focus" for layer in yaml.get("backbone", [])):
        fail(f"{src}: a v5.0-era model with a Focus stem; only v6.0+ models are supported")
    names = getattr(model, "names", None)
    if isinstance(names, dict):
        names = [names[k] for k in sorted(names)]
    nc = int(yaml["nc"])
    if not isinstance(names, (list, tuple)) or len(names) != nc:
        names = [f"class{i}" for i in range(nc)]
    anchors = yaml["anchors"]
    if isinstance(anchors, int):
        fail(f"{src}: auto-generated anchors ({anchors} per level) are not supported")
    config = {
        "depth_multiple": float(yaml["depth_multiple"]),
        "width_multiple": float(yaml["width_multiple"]),
        "nc": nc,
        "anchors": [[float(a) for a in level] for level in anchors],
    }
    tensors = collect(zf, prefix, state_dict(model), fp32)
    # Training's autoanchor rewrites the anchors buffer, not the yaml: the tensor is the truth.
    for name, st, shape, data in tensors:
        if name.endswith(".anchors") and shape == [3, 3, 2] and st in ("F16", "F32"):
            vals = struct.unpack(f"<{len(data) // (2 if st == 'F16' else 4)}{'e' if st == 'F16' else 'f'}", data)
            config["anchors"] = [[round(v * s, 4) for v in vals[i * 6:(i + 1) * 6]]
                                 for i, s in enumerate((8, 16, 32))]
    write_safetensors(dst, tensors, {
        "format": "pt",
        "usv_vision.model": "yolov5",
        "usv_vision.config": json.dumps(config),
        "usv_vision.names": json.dumps(list(names)),
        "usv_vision.source": os.path.basename(src),
    })
    print(f"{dst}: {len(tensors)} tensors, nc={nc}, depth={config['depth_multiple']}, "
          f"width={config['width_multiple']}")


if __name__ == "__main__":
    main(sys.argv[1:])
