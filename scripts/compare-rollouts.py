#!/usr/bin/env python3
"""Where a policy's rollouts leave the expert's path, scene by scene.

Reads two recordings of the same scene seeds (stwam-sim --record): the scripted expert's and a policy's.
For every unshifted seed in both it prints the gripper's distance in the plane from the expert's at
chosen control steps (median and mean over the seeds) and, for pick_place, where the policy first
closes the gripper against where the expert does: the planar distance, the height difference and the
yaw of each. A policy that leaves the expert's path in its first chunk lost the object there; one that
follows it and then drifts lost it later.

  stwam-sim --policy=expert --task=pick_place --episodes=20 --seed=200000 --camera_size=64 --record=out/exp
  stwam-sim --server=localhost:50051 --task=pick_place --episodes=20 --seed=200000 --camera_size=64 \\
      --record=out/pol
  python3 scripts/compare-rollouts.py --expert=out/exp --policy=out/pol --task=pick_place

Standard library only.
"""
import argparse
import array
import json
import math
import os
import statistics
import sys

GRIPPER = 6  # Action dimension of the gripper command (-1 open .. +1 closed).
YAW = 5      # State dimension of the eef orientation's z (axis-angle; the gripper points down).


def read_rows(path, width):
    values = array.array("f")
    with open(path, "rb") as f:
        values.frombytes(f.read())
    if sys.byteorder != "little":
        values.byteswap()
    return [values[i:i + width] for i in range(0, len(values) - width + 1, width)]


def load(data, task):
    """{seed: {"success", "states", "actions"}} of the unshifted `task` episodes in recording `data`."""
    layout = json.load(open(os.path.join(data, "dataset.json")))
    episodes = {}
    for name in sorted(os.listdir(data)):
        path = os.path.join(data, name)
        if not name.startswith("episode_"):
            continue
        meta = json.load(open(os.path.join(path, "meta.json")))
        if meta["task"] != task or meta.get("shift", "none") != "none":
            continue
        episodes[meta["seed"]] = {
            "success": meta.get("success", False),
            "states": read_rows(os.path.join(path, "states.f32"), layout["state_dim"]),
            "actions": read_rows(os.path.join(path, "actions.f32"), layout["action_dim"])}
    return episodes


def first_close(actions):
    """The first step whose gripper command closes, or the last step if none does."""
    return next((t for t, a in enumerate(actions) if a[GRIPPER] > 0), len(actions) - 1)


def planar(a, b):
    return math.hypot(a[0] - b[0], a[1] - b[1]) * 100


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--expert", required=True, help="the expert's recording")
    ap.add_argument("--policy", required=True, help="the policy's recording of the same seeds")
    ap.add_argument("--task", default="pick_place")
    ap.add_argument("--steps", default="4,8,12,16,24,32", help="control steps to compare at")
    args = ap.parse_args()
    steps = [int(s) for s in args.steps.split(",")]
    expert = {s: e for s, e in load(args.expert, args.task).items() if e["success"]}
    policy = {s: e for s, e in load(args.policy, args.task).items() if s in expert}
    if not policy:
        sys.exit(f"no {args.task} seed has a successful expert episode in {args.expert} and a policy "
                 f"episode in {args.policy}")

    def at(states, t):
        return states[min(t, len(states) - 1)]

    off = [[planar(at(p["states"], t), at(expert[s]["states"], t)) for t in steps] for s, p in policy.items()]
    print(f"{len(policy)} {args.task} seeds ({sum(p['success'] for p in policy.values())} solved by the policy); "
          "the gripper's planar distance from the expert's, cm")
    print("step   " + " ".join(f"{t:6d}" for t in steps))
    print("median " + " ".join(f"{statistics.median(col):6.1f}" for col in zip(*off)))
    print("mean   " + " ".join(f"{statistics.mean(col):6.1f}" for col in zip(*off)))
    if args.task != "pick_place":
        return
    print("\nseed     close (expert)  planar cm  dz cm  yaw (expert)")
    grasp = []
    for seed, p in policy.items():
        e = expert[seed]
        pc, ec = first_close(p["actions"]), first_close(e["actions"])
        ps, es = at(p["states"], pc), e["states"][ec]
        grasp.append(planar(ps, es))
        print(f"{seed:<8} {pc:5d} ({ec:3d})   {grasp[-1]:9.1f}  {(ps[2] - es[2]) * 100:+5.1f}  "
              f"{ps[YAW]:+.2f} ({es[YAW]:+.2f})")
    print(f"closes a median {statistics.median(grasp):.1f} cm from the expert's grasp; within 2 cm in "
          f"{sum(d < 2 for d in grasp)} of {len(grasp)}")


if __name__ == "__main__":
    main()
