#!/usr/bin/env python3
"""Unit tests of scripts/compare-rollouts.py on synthetic recordings: the distances at the chosen steps,
the grasp comparison and the seed matching. Run by ctest as tools.compare_rollouts."""

import array
import contextlib
import importlib.util
import io
import json
import sys
import tempfile
import unittest
import unittest.mock
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "compare-rollouts.py"
spec = importlib.util.spec_from_file_location("compare_rollouts", SCRIPT)
compare_rollouts = importlib.util.module_from_spec(spec)
spec.loader.exec_module(compare_rollouts)


def write_recording(root, episodes):
    """episodes: (seed, success, states [[8]], actions [[7]]) as stwam-sim --record lays them out."""
    root.mkdir(parents=True)
    (root / "dataset.json").write_text(json.dumps({"state_dim": 8, "action_dim": 7, "episodes": len(episodes)}))
    for i, (seed, success, states, actions) in enumerate(episodes):
        d = root / f"episode_{i:06d}"
        d.mkdir()
        (d / "meta.json").write_text(json.dumps({"task": "pick_place", "seed": seed, "success": success,
                                                 "shift": "none", "num_steps": len(states)}))
        (d / "states.f32").write_bytes(array.array("f", [v for row in states for v in row]).tobytes())
        (d / "actions.f32").write_bytes(array.array("f", [v for row in actions for v in row]).tobytes())


def straight(steps, dx, close_at, yaw=0.0):
    """A path moving dx metres in x per step, the gripper closing at `close_at`."""
    states = [[t * dx, 0, 0.1, 0, 0, yaw, 0, 0] for t in range(steps)]
    actions = [[dx, 0, 0, 0, 0, 0, 1.0 if t >= close_at else -1.0] for t in range(steps)]
    return states, actions


class CompareRolloutsTest(unittest.TestCase):
    def run_script(self, expert, policy, *extra):
        out = io.StringIO()
        argv = ["compare-rollouts.py", f"--expert={expert}", f"--policy={policy}", *extra]
        with contextlib.redirect_stdout(out), unittest.mock.patch.object(sys, "argv", argv):
            compare_rollouts.main()
        return out.getvalue()

    def test_distances_and_grasp(self):
        with tempfile.TemporaryDirectory() as tmp:
            tmp = Path(tmp)
            # Seed 1: the policy moves 1 cm per step where the expert moves 2 cm, and closes 5 steps later.
            write_recording(tmp / "exp", [(1, True, *straight(20, 0.02, 10)), (2, True, *straight(20, 0.0, 5)),
                                          (3, False, *straight(20, 0.0, 5))])
            write_recording(tmp / "pol", [(1, False, *straight(20, 0.01, 15, yaw=0.5)),
                                          (2, True, *straight(20, 0.0, 5)), (3, False, *straight(20, 0.0, 5)),
                                          (4, False, *straight(20, 0.0, 5))])
            text = self.run_script(tmp / "exp", tmp / "pol", "--steps=4,8")
        lines = text.splitlines()
        # Seeds 1 and 2 only: 3's expert failed, 4 has no expert episode.
        self.assertIn("2 pick_place seeds (1 solved by the policy)", lines[0])
        # At step 4 seed 1 is 4 cm behind, seed 2 on the path: median 2.0, mean 2.0; at step 8, 8 cm.
        self.assertEqual(lines[2].split(), ["median", "2.0", "4.0"])
        self.assertEqual(lines[3].split(), ["mean", "2.0", "4.0"])
        # Seed 1 closes at 15 at x = 0.15 against the expert's 10 at x = 0.20: 5 cm, yaw 0.5 against 0.
        row = next(line for line in lines if line.startswith("1 ")).split()
        self.assertEqual(row[:4], ["1", "15", "(", "10)"])
        self.assertAlmostEqual(float(row[4]), 5.0, places=1)
        self.assertEqual(row[6:], ["+0.50", "(+0.00)"])
        self.assertIn("closes a median 2.5 cm from the expert's grasp; within 2 cm in 1 of 2", lines[-1])

    def test_no_common_seed_is_an_error(self):
        with tempfile.TemporaryDirectory() as tmp:
            tmp = Path(tmp)
            write_recording(tmp / "exp", [(1, True, *straight(5, 0.01, 2))])
            write_recording(tmp / "pol", [(9, False, *straight(5, 0.01, 2))])
            with self.assertRaises(SystemExit) as e:
                self.run_script(tmp / "exp", tmp / "pol")
            self.assertIn("no pick_place seed", str(e.exception.code))


if __name__ == "__main__":
    unittest.main()
