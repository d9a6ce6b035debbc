#!/usr/bin/env python3
"""Golden outputs for the dehazing parity tests, from the PyTorch reference in
dehaze_reference.py (seeded weights, so no weights are committed) and scikit-image's metrics.
Run through tools/make_goldens.sh.

usage: make_dehaze_goldens.py YOLO_FIXTURE_IMAGES OUT_DIR

Writes into OUT_DIR (tests/fixtures/dehaze):
  generator.json/.bin       generator output for the deterministic 64x96 input
  disc_patch.json/.bin      PatchGAN discriminator output for a 160x224 input
  disc_fc.json/.bin         fully connected head (160x224) output
  frame_reference.png       horses.png through the reference frame path (bicubic to 416x256,
                            generator, bicubic back, 8-bit), and frame_pad.png (reflect pad)
  partial_state_dict.pt     torch.save of the generator's first 12 tensors in fp16
  pairs/*.png, metrics.json image pairs and scikit-image's PSNR / MSE / SSIM for them
"""
import json
import os
import sys

import cv2
import numpy as np
import torch
from skimage.metrics import mean_squared_error, peak_signal_noise_ratio, structural_similarity

sys.path.insert(0, os.path.dirname(__file__))
import dehaze_reference as R  # noqa: E402

torch.set_grad_enabled(False)


def save(out, name, y):
    y = y.float().contiguous().numpy()
    y.astype("<f4").tofile(os.path.join(out, name + ".bin"))
    with open(os.path.join(out, name + ".json"), "w") as f:
        json.dump({"shape": list(y.shape), "min": float(y.min()), "max": float(y.max()),
                   "std": float(y.std())}, f, indent=1)


def frame(gen, rgb, mode):
    """The frame path the Rust GanDehazer implements, in the reference's terms."""
    h, w = rgb.shape[:2]
    x = (rgb.astype(np.float32) / np.float32(255) - np.float32(0.5)) / np.float32(0.5)
    run = lambda a: gen(torch.from_numpy(np.ascontiguousarray(a.transpose(2, 0, 1)))[None])[0].numpy().transpose(1, 2, 0)
    if mode == "reference":
        h32, w32 = h // 32 * 32, w // 32 * 32
        small = cv2.resize(x, (w32, h32), interpolation=cv2.INTER_CUBIC) if (h32, w32) != (h, w) else x
        y = run(small)
        y = cv2.resize(y, (w, h), interpolation=cv2.INTER_CUBIC) if (h32, w32) != (h, w) else y
    else:
        ph, pw = -h % 32, -w % 32
        y = run(np.pad(x, ((0, ph), (0, pw), (0, 0)), mode="reflect"))[:h, :w]
    return np.clip((y + 1) * 127.5, 0, 255).astype(np.uint8)


def metrics(a, b):
    return {
        "mse": float(mean_squared_error(a, b)),
        "psnr": float(peak_signal_noise_ratio(a, b, data_range=255)),
        "ssim": float(structural_similarity(a, b, channel_axis=2, data_range=255)),
        "ssim_gaussian": float(structural_similarity(a, b, channel_axis=2, data_range=255, gaussian_weights=True,
                                                     sigma=1.5, use_sample_covariance=False)),
    }


def main(images, out):
    os.makedirs(os.path.join(out, "pairs"), exist_ok=True)
    gen = R.seed_model(R.Generator()).eval()
    save(out, "generator", gen(R.pattern(3, 64, 96)))
    disc = R.seed_model(R.Discriminator()).eval()
    save(out, "disc_patch", disc(R.pattern(3, 160, 224)))
    fc = R.seed_model(R.Discriminator(fc_input=(160, 224))).eval()
    save(out, "disc_fc", fc(R.pattern(3, 160, 224)))

    # A torch-written fp16 state_dict (the generator's first tensors) for the converter test.
    sd = gen.state_dict()
    part = {k: (sd[k].half() if sd[k].is_floating_point() else sd[k]) for k in list(sd)[:12]}
    torch.save(part, os.path.join(out, "partial_state_dict.pt"))

    horses = cv2.imread(os.path.join(images, "horses.png"))[..., ::-1]
    for mode in ("reference", "pad"):
        cv2.imwrite(os.path.join(out, f"frame_{mode}.png"), frame(gen, horses, mode)[..., ::-1])

    # Real image pairs for the metrics: a photo against a blurred + noisy copy and a hazy copy.
    rng = np.random.default_rng(11)
    pairs = []
    kite = cv2.imread(os.path.join(images, "kite.png"))
    noisy = np.clip(cv2.GaussianBlur(kite, (5, 5), 1.2).astype(np.float64) + rng.normal(0, 6, kite.shape), 0, 255)
    cv2.imwrite(os.path.join(out, "pairs", "kite_degraded.png"), noisy.astype(np.uint8))
    pairs.append(("kite.png", "kite_degraded.png"))
    person = cv2.imread(os.path.join(images, "person.png")).astype(np.float64)
    t = np.linspace(0.9, 0.35, person.shape[1])[None, :, None]
    hazy = np.clip(person * t + 0.85 * 255 * (1 - t), 0, 255).astype(np.uint8)
    cv2.imwrite(os.path.join(out, "pairs", "person_hazy.png"), hazy)
    pairs.append(("person.png", "person_hazy.png"))
    result = []
    for clear, other in pairs:
        a = cv2.imread(os.path.join(images, clear))[..., ::-1]
        b = cv2.imread(os.path.join(out, "pairs", other))[..., ::-1]
        result.append({"clear": clear, "other": other, **metrics(a, b)})
    with open(os.path.join(out, "metrics.json"), "w") as f:
        json.dump({"reference": "scikit-image structural_similarity / peak_signal_noise_ratio / mean_squared_error",
                   "pairs": result}, f, indent=1)
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main(*sys.argv[1:3])
