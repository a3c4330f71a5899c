#!/usr/bin/env python3
"""Unit tests of scripts/gpu_check.py (the JSON side of scripts/gpu-check.sh) on synthetic inputs:
the summary table and its ratios, the ParityDevice reading, the no-CAIR config, the staging copy and
the environment report. Run by ctest as tools.gpu_check."""

import contextlib
import importlib.util
import io
import json
import sys
import tempfile
import unittest
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "scripts"))
import gpu_check  # noqa: E402


def bench_report(batch, total, vae=1.0):
    stages = {k: {"mean": 0.0, "median": 0.0, "p90": 0.0} for k in gpu_check.STAGES + ["text", "total"]}
    stages["total"] = {"mean": total, "median": total, "p90": total}
    stages["vae"] = {"mean": vae, "median": vae, "p90": vae}
    return {"batch": batch, "stages_ms": stages, "chunks_per_second": 1000.0 * batch / total}


def write(path, value):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(value if isinstance(value, str) else json.dumps(value))


class SummaryTest(unittest.TestCase):
    def make_run(self, out, official_cair=False, with_nocair=True):
        write(out / "run.json", {"device": "cuda", "preset": "paper-libero", "dtype": "bf16", "batches": [1, 4]})
        write(out / "cxx.json", [bench_report(1, 50.0), bench_report(4, 120.0)])
        if with_nocair:
            write(out / "cxx_nocair.json", [bench_report(1, 20.0, vae=2.5), bench_report(4, 60.0)])
        official = {"build": {"cair_error": "RuntimeError: transformers ? has no Qwen3-VL"}, "results": {
            "1": {"official": dict(bench_report(1, 80.0), mode="infer_action", cair=official_cair)},
            "4": {"official": {"batch": 4, "error": "OutOfMemoryError: CUDA out of memory"}}}}
        write(out / "official" / "summary.json", official)
        write(out / "config.json", {"cair": {"enabled": True}})
        write(out / "steps.jsonl", '{"step": "env", "rc": 0, "seconds": 1.0, "log": "logs/env.log"}\n'
                                   '{"step": "official", "rc": 1, "seconds": 9.5, "log": "logs/official.log"}\n')
        write(out / "parity_device.json", {"testsuites": [{"name": "ParityDevice", "testsuite": [
            {"name": "Float32MatchesOfficial", "status": "RUN", "result": "COMPLETED"},
            {"name": "BFloat16CloseToOfficial", "status": "RUN", "result": "COMPLETED",
             "bf16_max_abs_diff": "0.01", "bf16_relative_to_scale": "0.02",
             "failures": [{"failure": "err 0.5 > 0.08"}]}]}]})

    def summarize(self, out):
        with contextlib.redirect_stdout(io.StringIO()) as printed:
            self.assertEqual(gpu_check.main(["summary", f"--out={out}"]), 0)
        return json.loads((out / "summary.json").read_text()), printed.getvalue()

    def test_ratio_uses_the_cxx_run_without_cair_when_the_official_side_has_none(self):
        with tempfile.TemporaryDirectory() as d:
            out = Path(d)
            self.make_run(out)
            summary, printed = self.summarize(out)
        row1, row4 = summary["rows"]
        self.assertEqual(row1["batch"], 1)
        self.assertEqual(row1["cxx"]["total_ms"], 50.0)
        self.assertEqual(row1["cxx_nocair"]["stages_ms"]["vae"], 2.5)
        self.assertEqual(row1["official"]["mode"], "infer_action")
        self.assertEqual(row1["ratio_basis"], "cxx_nocair")
        self.assertAlmostEqual(row1["ratio_official_over_cxx"], 4.0)
        self.assertEqual(row4["official"]["error"], "OutOfMemoryError: CUDA out of memory")
        self.assertNotIn("ratio_official_over_cxx", row4)
        self.assertEqual(summary["steps"]["official"]["rc"], 1)
        self.assertIn("official model built without CAIR: RuntimeError", " ".join(summary["notes"]))
        self.assertIn("compares against the C++ run without CAIR", " ".join(summary["notes"]))
        self.assertIn("4.00x", printed)
        self.assertIn("FAILED", printed)
        self.assertIn("official (rc 1)", printed)

    def test_ratio_uses_the_full_cxx_run_when_the_official_side_has_cair(self):
        with tempfile.TemporaryDirectory() as d:
            out = Path(d)
            self.make_run(out, official_cair=True)
            summary, _ = self.summarize(out)
        self.assertEqual(summary["rows"][0]["ratio_basis"], "cxx")
        self.assertAlmostEqual(summary["rows"][0]["ratio_official_over_cxx"], 1.6)

    def test_parity_results_count_and_keep_the_bf16_error(self):
        with tempfile.TemporaryDirectory() as d:
            out = Path(d)
            self.make_run(out)
            parity = gpu_check.parity_results(out / "parity_device.json")
            missing = gpu_check.parity_results(out / "absent.json")
        self.assertEqual((parity["passed"], parity["failed"], parity["skipped"]), (1, 1, 0))
        bf16 = parity["tests"][1]
        self.assertEqual(bf16["name"], "ParityDevice.BFloat16CloseToOfficial")
        self.assertEqual(bf16["bf16_relative_to_scale"], "0.02")
        self.assertEqual(bf16["failures"], ["err 0.5 > 0.08"])
        self.assertIn("did not run", missing["error"])

    def test_a_single_bench_report_is_read_as_one_batch(self):
        self.assertEqual(list(gpu_check._by_batch(bench_report(2, 10.0))), [2])
        self.assertEqual(gpu_check._by_batch(None), {})


class FilesTest(unittest.TestCase):
    def test_nocair_turns_cair_off_and_keeps_the_rest(self):
        with tempfile.TemporaryDirectory() as d:
            src, dst = Path(d) / "in.json", Path(d) / "out.json"
            write(src, {"image_width": 448, "cair": {"enabled": True, "vlm_dim": 2560}})
            gpu_check.main(["nocair", str(src), str(dst)])
            config = json.loads(dst.read_text())
        self.assertEqual(config, {"image_width": 448, "cair": {"enabled": False, "vlm_dim": 2560}})

    def test_copy_tree_leaves_large_files_and_caches_behind(self):
        with tempfile.TemporaryDirectory() as d:
            src, dst = Path(d) / "src", Path(d) / "dst"
            write(src / "pkg" / "a.py", "x = 1\n")
            write(src / "pkg" / "__pycache__" / "a.cpython-311.pyc", "cache")
            write(src / "big.bin", "0" * 2048)
            skipped = gpu_check._copy_tree(src, dst, max_file=1024)
            copied = sorted(str(p.relative_to(dst)) for p in dst.rglob("*") if p.is_file())
        self.assertEqual(skipped, ["big.bin"])
        self.assertEqual(copied, ["pkg/a.py"])

    def test_stage_configs_without_a_bench_writes_none(self):
        with tempfile.TemporaryDirectory() as d, contextlib.redirect_stderr(io.StringIO()) as err:
            self.assertEqual(gpu_check.stage_configs(Path(d), None), [])
        self.assertIn("no configs/ staged", err.getvalue())


class EnvTest(unittest.TestCase):
    @unittest.skipUnless(importlib.util.find_spec("torch"), f"{sys.executable} has no torch (python3-torch)")
    def test_env_reports_torch_and_every_prerequisite(self):
        with tempfile.TemporaryDirectory() as d, contextlib.redirect_stderr(io.StringIO()):
            out = Path(d)
            rc = gpu_check.main(["env", f"--out={out}", f"--deps={out / 'no-deps'}", f"--torch_python={sys.executable}",
                                 "--device=cpu"])
            env = json.loads((out / "env.json").read_text())
            facts = dict(line.split("=", 1) for line in (out / "env.sh").read_text().splitlines())
        self.assertEqual(rc, 0)
        self.assertEqual(env["device"], "cpu")
        self.assertIn("version", env["torch"])
        self.assertEqual(facts["TORCH_OK"], "'1'")
        self.assertEqual(set(env["prerequisites"]), {
            "cmake", "c++", "ninja", "pkg-config", "nlohmann_json", "libpcre2-8", "icu-uc", "googletest", "torch",
            "nvcc (find_package(Torch) with CUDA)"})
        self.assertTrue(env["prerequisites"]["cmake"]["found"])
        self.assertTrue(env["prerequisites"]["torch"]["found"])

    def test_env_without_torch_says_so(self):
        with tempfile.TemporaryDirectory() as d, contextlib.redirect_stderr(io.StringIO()) as err:
            out = Path(d)
            gpu_check.main(["env", f"--out={out}", "--torch_python=/nonexistent/python3", "--device=cuda"])
            facts = (out / "env.sh").read_text()
        self.assertIn("TORCH_OK='0'", facts)
        self.assertIn("cannot import torch", err.getvalue())


if __name__ == "__main__":
    unittest.main(verbosity=2)
