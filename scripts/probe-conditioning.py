#!/usr/bin/env python3
"""Which input does a model's action chunk follow: the image or the robot state?

For the first --episodes unshifted expert episodes of --task in --data (stwam-sim --record) and each
control step t of --steps, every model gets the recorded frame and state at t (through stwam-act with
the episode's instruction, the mean chunk over --seeds noise seeds) and three variants of the query:
as recorded, with the images rotated by one episode (episode i's state, episode i+1's frame), and with
the states rotated. Over the first --actions actions of the chunk, in the --dims action dimensions (by
default the plane, x and y; 5 is the yaw rotation), it prints the
mean distance from the prediction to the expert's own chunk and to the episodes' average chunk, the
spread of the predictions against the expert chunks' spread, and for each swap the distance to the
chunk of the episode whose frame and whose state the query got. A chunk that follows the state when
the image is what tells the episodes apart (where the object lies) copies the demonstrations' path
instead of looking.

  /usr/bin/python3 scripts/probe-conditioning.py --data=out/demos --task=pick_place --steps=0,5,10 \\
      bundled=models/default

Needs python3-numpy and a build with stwam-act (--build_dir).
"""
import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from probe_lib import load_episodes, model_image, run_act  # noqa: E402


def chunk_at(actions, t, horizon):
    """The expert's chunk from step t, the last action repeated past the episode's end."""
    return actions[np.minimum(np.arange(t, t + horizon), len(actions) - 1)]


def distance(a, b, dims):
    """Mean absolute difference in the action dimensions `dims` over chunks [N, K, A] (b may broadcast)."""
    return float(np.abs(a[..., dims] - b[..., dims]).mean())


def probe_step(args, model_dir, episodes, t):
    n, seeds = len(episodes), args.seeds
    steps = [min(t, len(e["states"]) - 1) for e in episodes]
    frames = model_image(np.stack([e["frame"](s) for e, s in zip(episodes, steps)]))
    states = np.stack([e["states"][s] for e, s in zip(episodes, steps)])
    expert = np.stack([chunk_at(e["actions"], s, args.actions) for e, s in zip(episodes, steps)])
    nxt = np.roll(np.arange(n), -1)

    # The three variants (as recorded, images swapped, states swapped) in one stwam-act call: one model load.
    images = np.concatenate([frames, frames[nxt], frames])
    inputs = np.concatenate([states, states, states[nxt]])
    out = run_act(args.build_dir, model_dir, np.repeat(images, seeds, 0), np.repeat(inputs, seeds, 0),
                  np.tile(np.arange(seeds), 3 * n), episodes[0]["instruction"])["actions"]
    pred, image_swap, state_swap = out.reshape(3, n, seeds, *out.shape[1:]).mean(2)[:, :, :args.actions]
    average = expert.mean(0, keepdims=True)
    pairs = [(expert, average), (pred, pred.mean(0, keepdims=True)), (pred, expert), (pred, average),
             (image_swap, expert[nxt]), (image_swap, expert), (state_swap, expert), (state_swap, expert[nxt])]
    print("%4d | %6.4f %6.4f | %6.4f %6.4f | %6.4f %6.4f | %6.4f %6.4f" % (
        t, *(distance(a, b, args.dims) for a, b in pairs)))


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", required=True, help="recorded episodes (stwam-sim --record)")
    p.add_argument("--task", default="pick_place")
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--steps", default="0,5,10,15", help="control steps, comma-separated")
    p.add_argument("--seeds", type=int, default=4, help="noise seeds averaged per query")
    p.add_argument("--actions", type=int, default=8, help="leading actions of the chunk compared")
    p.add_argument("--dims", default="0,1", help="action dimensions compared, comma-separated (5: yaw)")
    p.add_argument("--build_dir", default="build/release")
    p.add_argument("models", nargs="+", help="NAME=MODEL_DIR")
    args = p.parse_args()
    args.dims = [int(d) for d in args.dims.split(",")]
    episodes = load_episodes(args.data, args.task, args.episodes)
    if len(episodes) < 2:
        sys.exit("need at least 2 episodes to swap inputs between")
    print(f"{len(episodes)} {args.task} episodes, first {args.actions} actions, mean |difference| in action "
          f"dimensions {args.dims}, {args.seeds} noise seeds per query")
    for spec in args.models:
        name, _, model_dir = spec.partition("=")
        print(f"\n{name} ({model_dir})")
        print("   t | spread: expert  model | model to: own   average | image swapped, to: image's  state's "
              "| state swapped, to: image's  state's")
        for t in (int(x) for x in args.steps.split(",")):
            probe_step(args, model_dir, episodes, t)


if __name__ == "__main__":
    main()
