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
stwam-act (--build_dir); scripts/probe_lib.py reads the episodes and runs stwam-act.
"""
import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from probe_lib import load_episodes, model_image, run_act  # noqa: E402


def offsets(episodes):
    """First frames [N, H, W, 3], start states [N, S], object and target offsets [N, 2]: the object is
    the expert's lowest gripper point (where it grasps or pushes), the target where the episode ends."""
    s = [e["states"] for e in episodes]
    return (np.stack([e["frame"](0) for e in episodes]), np.stack([x[0] for x in s]),
            np.stack([x[np.argmin(x[:, 2]), :2] - x[0, :2] for x in s]), np.stack([x[-1, :2] - x[0, :2] for x in s]))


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
    images, states, objects, targets = offsets(load_episodes(args.data, args.task))
    n = len(images)
    folds = np.array_split(np.random.default_rng(0).permutation(n), 5)
    image = model_image(images)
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
        maps = run_act(args.build_dir, model_dir, image, states, np.arange(n))["current_dino"]
        half = maps.shape[-1] // 2
        features += [(name + " DINO", maps.reshape(n, -1)),
                     (name + " DINO, front half", maps[..., :half].reshape(n, -1)),
                     (name + " DINO, wrist half", maps[..., half:].reshape(n, -1))]
    for name, x in features:
        print_row(name, ridge_cv(x, objects, folds), ridge_cv(x, targets, folds))


if __name__ == "__main__":
    main()
