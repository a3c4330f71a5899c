#!/usr/bin/env python3
"""Linear probe: how well does a model's current-frame DINO map locate a task's object and target?

For every unshifted expert episode of --task in --data (stwam-sim --record), the first frame's
composed image (front | wrist) goes through each model's DINO encoder (stwam-act writes the map), and
ridge regression, 5-fold cross-validated, predicts two offsets from the gripper's start: the object
(the expert's lowest gripper point: where it grasps or pushes) and the target (where the expert's
episode ends). The raw pixels and a mean predictor are the baselines. A policy that misses the object
although its encoder's map locates it is limited after the encoder, not by it.

  /usr/bin/python3 scripts/probe-encoder.py --data=out/demos --task=pick_place \\
      bundled=models/default random=out/random-demo

A model directory per NAME=DIR; a random-weight one: `stwam-train --preset=demo --steps=1 --lr=0
--train_dino --max_episodes=4 --data=... --out=out/random-demo`. Needs python3-numpy and a build with
stwam-act (--build_dir). Safetensors are read and written here with numpy (a few lines), because
Debian 12 packages no Python safetensors library.
"""
import argparse
import json
import os
import struct
import subprocess
import sys
import tempfile

import numpy as np

DTYPES = {"F32": np.float32, "I64": np.int64}


def write_safetensors(path, tensors):
    header, blobs, offset = {}, [], 0
    for name, array in tensors.items():
        data = np.ascontiguousarray(array).tobytes()
        code = {np.dtype(np.float32): "F32", np.dtype(np.int64): "I64"}[array.dtype]
        header[name] = {"dtype": code, "shape": list(array.shape), "data_offsets": [offset, offset + len(data)]}
        blobs.append(data)
        offset += len(data)
    text = json.dumps(header).encode()
    text += b" " * (-len(text) % 8)
    with open(path, "wb") as f:
        f.write(struct.pack("<Q", len(text)) + text + b"".join(blobs))


def read_safetensors(path):
    with open(path, "rb") as f:
        raw = f.read()
    n = struct.unpack("<Q", raw[:8])[0]
    out = {}
    for name, v in json.loads(raw[8:8 + n]).items():
        if name == "__metadata__" or v["dtype"] not in DTYPES:
            continue
        begin, end = v["data_offsets"]
        out[name] = np.frombuffer(raw[8 + n + begin:8 + n + end], DTYPES[v["dtype"]]).reshape(v["shape"])
    return out


def load_episodes(data, task):
    """First frames [N, H, W, 3] (the cameras side by side, in the dataset's order), start states [N, S],
    object and target offsets [N, 2]."""
    layout = json.load(open(os.path.join(data, "dataset.json")))
    cams, sdim = layout["cameras"], layout["state_dim"]
    images, states, objects, targets = [], [], [], []
    for name in sorted(os.listdir(data)):
        if not name.startswith("episode_"):
            continue
        path = os.path.join(data, name)
        meta = json.load(open(os.path.join(path, "meta.json")))
        if meta["task"] != task or meta.get("shift", "none") != "none" or not meta.get("success", True):
            continue
        s = np.fromfile(os.path.join(path, "states.f32"), np.float32).reshape(-1, sdim)
        frames = [np.fromfile(os.path.join(path, c["name"] + ".rgb"), np.uint8, count=c["height"] * c["width"] * 3)
                  .reshape(c["height"], c["width"], 3) for c in cams]
        images.append(np.concatenate(frames, 1))
        states.append(s[0])
        objects.append(s[np.argmin(s[:, 2]), :2] - s[0, :2])
        targets.append(s[-1, :2] - s[0, :2])
    if not images:
        sys.exit(f"no unshifted successful {task} episodes in {data}")
    return np.stack(images), np.stack(states), np.stack(objects), np.stack(targets)


def dino_maps(build_dir, model_dir, image, state):
    """The model's current-frame DINO map [N, D, h, w] of `image` ([N, 3, H, W] in [-1, 1])."""
    config = json.load(open(os.path.join(model_dir, "config.json")))
    text = config["text"]
    n = len(image)
    with tempfile.TemporaryDirectory() as tmp:
        inputs, out = os.path.join(tmp, "in.safetensors"), os.path.join(tmp, "out.safetensors")
        write_safetensors(inputs, {"image": image, "state": state,
                                   "context": np.zeros((n, text["max_length"], config["mot"]["text_dim"]), np.float32),
                                   "noise_seed": np.arange(n, dtype=np.int64)})
        subprocess.run([os.path.join(build_dir, "model", "stwam-act"), "--model_dir=" + model_dir,
                        "--inputs=" + inputs, "--out=" + out], check=True, stdout=subprocess.DEVNULL)
        return read_safetensors(out)["current_dino"].astype(np.float32)


def ridge_cv(x, y, folds, lambdas=(1, 10, 100, 1e3, 1e4, 1e5)):
    """Median and RMS held-out error of ridge regression x -> y, the best lambda of `lambdas` (by RMS)."""
    x = (x - x.mean(0)) / (x.std(0) + 1e-6)
    errors = {lam: [] for lam in lambdas}
    for held in folds:
        train = np.setdiff1d(np.arange(len(x)), held)
        mean = y[train].mean(0)
        kernel = x[train] @ x[train].T  # Dual form: far fewer episodes than features. One kernel per fold.
        cross = x[held] @ x[train].T
        for lam in lambdas:
            alpha = np.linalg.solve(kernel + lam * np.eye(len(train)), y[train] - mean)
            errors[lam].append(np.linalg.norm(cross @ alpha + mean - y[held], axis=1))
    results = [(np.median(e), np.sqrt(np.mean(e ** 2))) for e in (np.concatenate(v) for v in errors.values())]
    return min(results, key=lambda r: r[1])


def print_row(name, obj, target):
    """One table row: median / rms errors (metres) of the object and the target offsets, in cm."""
    print("  %-34s object %4.1f / %4.1f   target %4.1f / %4.1f" % (name, obj[0] * 100, obj[1] * 100,
                                                                   target[0] * 100, target[1] * 100))


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", required=True, help="recorded episodes (stwam-sim --record)")
    p.add_argument("--task", default="pick_place")
    p.add_argument("--build_dir", default="build/release")
    p.add_argument("models", nargs="+", help="NAME=MODEL_DIR")
    args = p.parse_args()
    images, states, objects, targets = load_episodes(args.data, args.task)
    n = len(images)
    folds = np.array_split(np.random.default_rng(0).permutation(n), 5)
    image = (images.astype(np.float32) / 127.5 - 1).transpose(0, 3, 1, 2).copy()
    print(f"{n} {args.task} episodes; offsets' spread (std, cm): object {np.round(objects.std(0) * 100, 1)}, "
          f"target {np.round(targets.std(0) * 100, 1)}")
    print("held-out error in cm, median / rms, of the offsets from the gripper's start (5-fold ridge):")

    def spread(y):
        e = np.linalg.norm(y - y.mean(0), axis=1)
        return np.median(e), np.sqrt(np.mean(e ** 2))

    print_row("the mean (no image)", spread(objects), spread(targets))
    features = [("pixels", image.reshape(n, -1))]
    for i, spec in enumerate(args.models, 1):
        name, _, model_dir = spec.partition("=")
        print(f"  [{i}/{len(args.models)}] encoding with {model_dir} ...", file=sys.stderr)
        maps = dino_maps(args.build_dir, model_dir, image, states.astype(np.float32))
        half = maps.shape[-1] // 2
        features += [(name + " DINO", maps.reshape(n, -1)),
                     (name + " DINO, front half", maps[..., :half].reshape(n, -1)),
                     (name + " DINO, wrist half", maps[..., half:].reshape(n, -1))]
    for name, x in features:
        print_row(name, ridge_cv(x, objects, folds), ridge_cv(x, targets, folds))


if __name__ == "__main__":
    main()
