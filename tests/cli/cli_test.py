#!/usr/bin/env python3
"""Command lines of the stwam binaries (ctest `cli.<binary>`, label `unit`; standard library only).

  cli_test.py BINARY_NAME --binary=PATH

For the binary: `--help` exits 0 and lists the binary's own flags (common/flags.h installs the usage
config; abseil's default lists only flags of a file named after the binary and says "No flags
matched"), `--version` prints "<name> <version>", the `--flag value` form parses like `--flag=value`,
and bad command lines exit 2 with a message naming the flag. Every check runs without a server or a
robot, and without a model file but stwam-act's --instruction check, which runs the bundled
models/default. An empty or missing PATH (the binary is not part of this build) is a skip
(exit 77) that says so.
"""

import argparse
import json
import os
import re
import struct
import subprocess
import sys
import tempfile

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "deploy"))
from deploy_lib import check, skip  # noqa: E402  (the deployment tests' helpers, standard library only)
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "scripts"))
import safetensors_io  # noqa: E402  (standard library only)

# Flags each binary must list under --help: its own and, for the clients, the shared connection flags
# (client/connection_flags.h).
CONNECTION_FLAGS = ["server", "tls", "tls_root_certs", "tls_client_cert", "tls_client_key", "tls_server_name",
                    "auth_token_file", "affinity_header", "act_timeout_ms", "connect_timeout_s"]
OWN_FLAGS = {
    "stwam-server": ["model_dir", "preset", "listen", "metrics_listen", "dtype", "max_batch_size", "tls_cert",
                     "tls_key", "tls_client_ca", "auth_token_file", "port_file"],
    "stwam-loadgen": ["sessions", "duration_s", "warmup_s", "encoding", "json"] + CONNECTION_FLAGS,
    "stwam-health": ["target", "service", "timeout_ms", "wait_s", "accept_not_serving", "quiet", "tls_ca",
                     "tls_cert", "tls_key", "authority"],
    "stwam-sim": ["policy", "task", "episodes", "record", "shift", "expert_detour"] + CONNECTION_FLAGS,
    "stwam-piper": ["instruction", "can", "cameras", "servo_hz", "dry_run", "yes"] + CONNECTION_FLAGS,
    "stwam-bench": ["preset", "model_dir", "config", "device", "dtype", "batch", "iters", "warmup", "threads",
                    "no_static_cache", "json", "count_params", "print_config", "cair"],
    "stwam-train": ["data", "preset", "init", "resume", "out", "steps", "batch_size", "lr", "video_frames",
                    "train_dino", "keep_stats", "ema_decay", "plot_only", "config_patch"],
    "stwam-act": ["model_dir", "inputs", "out", "threads", "no_static_cache", "one_by_one", "instruction"],
}


def run(binary, *args, timeout=60):
    p = subprocess.run([binary, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, timeout=timeout,
                       stdin=subprocess.DEVNULL)
    return p.returncode, p.stdout, p.stderr


def expect(binary, args, rc, text):
    """Runs `binary args`; its exit status must be `rc` and its output must contain `text`."""
    got_rc, out, err = run(binary, *args)
    shown = " ".join(args)
    check(got_rc == rc, f"{shown}: exit {got_rc}, expected {rc}\n{out}{err}")
    check(text in out + err, f"{shown}: output lacks {text!r}:\n{out}{err}")
    print(f"ok: {os.path.basename(binary)} {shown} -> {rc}, {text!r}")


def check_help(name, binary):
    for help_flag in ("--help", "--helpshort"):
        rc, out, err = run(binary, help_flag)
        check(rc == 0, f"{help_flag} exits {rc}:\n{out}{err}")
        check("No flags matched" not in out + err, f"{help_flag} says 'No flags matched':\n{out}{err}")
        missing = [f for f in OWN_FLAGS[name] if not re.search(rf"^\s+--{f} \(", out, re.M)]
        check(not missing, f"{help_flag} does not list --{', --'.join(missing)}:\n{out}")
        check("--flagfile" not in out, f"{help_flag} lists abseil's own flags (they belong under --helpfull)")
    rc, out, _ = run(binary, "--helpfull")
    check(rc == 0 and "--flagfile" in out, f"--helpfull exits {rc} or lacks abseil's --flagfile")
    rc, out, err = run(binary, "--version")
    check(rc == 0 and re.fullmatch(rf"{re.escape(name)} \d+\.\d+\.\d+\n", out), f"--version: {rc} {out!r}{err}")
    print(f"ok: {name} --help lists {len(OWN_FLAGS[name])} flags; --version {out.strip()!r}")


def check_common_errors(binary):
    expect(binary, ["--no_such_flag=1"], 2, "Unknown command line flag 'no_such_flag'")
    expect(binary, ["stray"], 2, "unexpected argument 'stray'")


def bench_checks(binary):
    # `--flag value` and `--flag=value` parse the same: the parameter counts of paper-libero, not tiny's.
    rc, spaced, err = run(binary, "--preset", "paper-libero", "--count_params", "--json")
    check(rc == 0, f"--preset paper-libero --count_params --json: exit {rc}\n{err}")
    rc, joined, err = run(binary, "--preset=paper-libero", "--count_params", "--json")
    check(rc == 0, f"--preset=paper-libero: exit {rc}\n{err}")
    rc, tiny, err = run(binary, "--count_params", "--json")
    check(rc == 0, f"--count_params (tiny): exit {rc}\n{err}")
    check(json.loads(spaced) == json.loads(joined), "--preset paper-libero and --preset=paper-libero differ")
    check(json.loads(spaced) != json.loads(tiny), "--preset paper-libero counted the tiny preset")
    print("ok: stwam-bench --preset paper-libero == --preset=paper-libero != tiny")
    # A timed run of the tiny preset, every setting in the spaced form.
    rc, out, err = run(binary, "--preset", "tiny", "--batch", "1,2", "--iters", "2", "--warmup", "0", "--threads", "1",
                       "--no_static_cache", "--json")
    check(rc == 0, f"timed tiny run: exit {rc}\n{err}")
    reports = json.loads(out)
    check([(r["model"], r["batch"], r["iters"], r["static_cache"], r["threads"]) for r in reports] ==
          [("stwam-tiny", 1, 2, False, 1), ("stwam-tiny", 2, 2, False, 1)], f"timed tiny run reports {reports}")
    check(all(r["stages_ms"]["total"]["median"] > 0 and r["chunks_per_second"] > 0 for r in reports),
          f"no timings: {reports}")
    print("ok: stwam-bench --preset tiny --batch 1,2 --iters 2 --json times both sizes of the tiny preset")
    rc, out, err = run(binary, "--preset", "demo", "--print_config")
    check(rc == 0 and json.loads(out)["name"] == "stwam-demo", f"--preset demo --print_config: exit {rc}\n{out}{err}")
    print("ok: stwam-bench --preset demo --print_config writes the demo config")
    expect(binary, ["--batch", "0"], 2, "--batch needs integers >= 1 separated by commas, got '0'")
    expect(binary, ["--batch", "1,,4"], 2, "--batch needs integers >= 1 separated by commas, got '1,,4'")
    expect(binary, ["--warmup=-1"], 2, "--warmup needs an integer >= 0, got '-1'")
    expect(binary, ["--iters", "x"], 2, "Illegal value 'x' specified for flag 'iters'")
    expect(binary, ["--dtype", "fp8"], 2, "--dtype must be float32, bfloat16 or float16")
    expect(binary, ["--preset", "tiny", "--config", "c.json"], 2, "give one of --preset, --model_dir and --config")


def train_checks(binary):
    with tempfile.TemporaryDirectory() as out:
        # No losses.csv: --plot_only draws nothing and names the file it would write.
        expect(binary, ["--plot_only", "--out", out], 0, os.path.join(out, "loss_curve.png"))
    expect(binary, ["--data", "d", "--out", "o", "--steps", "0"], 2, "--steps needs an integer >= 1, got '0'")
    expect(binary, ["--data", "d", "--out", "o", "--lr", "-1"], 2, "--lr needs a number >= 0, got '-1'")
    expect(binary, ["--data", "d", "--out", "o", "--video_frames", "3"], 2, "--video_frames needs an integer >= 5")
    expect(binary, ["--data", "d", "--out", "o", "--ema_decay", "1"], 2, "--ema_decay must be below 1")
    expect(binary, ["--out", "o"], 2, "--data is required")
    expect(binary, ["--data", "d", "--init", "a", "--resume", "b"], 2, "--init and --resume are exclusive")
    expect(binary, ["--plot_only"], 2, "--plot_only needs --out=MODEL_DIR")
    expect(binary, ["--data", "d", "--out", "o", "--init", "m", "--config_patch", "{}"], 2,
           "--config_patch changes a --preset")
    expect(binary, ["--data", "d", "--out", "o", "--config_patch", '{"mot": {"num_layer": 2}}'], 2,
           "--config_patch: ")
    expect(binary, ["--data", "d", "--out", "o", "--config_patch", '{"image_width": 64}'], 2,
           "--config_patch: ")
    expect(binary, ["--data", "d", "--out", "o", "--config_patch", "no_such_patch.json"], 2,
           "cannot read the file 'no_such_patch.json'")


def act_checks(binary):
    expect(binary, ["--model_dir", "m", "--inputs", "i"], 2, "--model_dir, --inputs and --out are required")
    with tempfile.TemporaryDirectory() as d:
        missing = os.path.join(d, "no_model")
        # All three parsed from the spaced form: the run gets as far as loading the model directory.
        expect(binary, ["--model_dir", missing, "--inputs", "i", "--out", "o"], 1, missing)
    act_instruction_checks(binary)


def act_instruction_checks(binary):
    """--instruction runs the model's text encoder: no 'context' is read, the same instruction gives the
    same chunk to equal queries, and another instruction another chunk."""
    model = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "models", "default")
    config = json.load(open(os.path.join(model, "config.json")))
    h, w, s = config["image_height"], config["image_width"], config["state_dim"]
    with tempfile.TemporaryDirectory() as d:
        inputs, out = os.path.join(d, "in.safetensors"), os.path.join(d, "out.safetensors")
        floats = lambda n, v: struct.pack("<%df" % n, *[v] * n)  # noqa: E731
        safetensors_io.write(inputs, {"image": ("F32", [2, 3, h, w], floats(6 * h * w, 0.1)),
                                      "state": ("F32", [2, s], floats(2 * s, 0.3)),
                                      "noise_seed": ("I64", [2], struct.pack("<2q", 5, 5))})
        args = ["--model_dir", model, "--inputs", inputs, "--out", out, "--threads", "1"]
        expect(binary, args, 1, "no tensor 'context'")
        chunks = {}
        for text in ("open the drawer", "push the cube to the green target"):
            expect(binary, args + ["--instruction", text], 0, "2 queries")
            _, shape, data = safetensors_io.read(out)["actions"]
            values = struct.unpack("<%df" % (len(data) // 4), data)
            half = len(values) // 2
            same = max(abs(a - b) for a, b in zip(values[:half], values[half:]))
            check(shape[0] == 2 and same < 1e-5, f"{text!r}: equal queries differ by {same} (batch rows, 1e-5)")
            chunks[text] = values[:half]
        diff = max(abs(a - b) for a, b in zip(*chunks.values()))
        check(diff > 1e-4, f"two instructions gave the same chunk (max difference {diff})")
        print(f"ok: stwam-act --instruction: two instructions differ by up to {diff:.4f}")


def server_checks(binary):
    expect(binary, ["--preset", "tiny", "--max_batch_size", "0"], 2, "--max_batch_size")
    expect(binary, ["--preset", "tiny", "--model_dir", "m"], 2, "give one of --model_dir and --preset")


def loadgen_checks(binary):
    expect(binary, ["--sessions", "0"], 2, "--sessions must be >= 1")
    expect(binary, ["--tls_root_certs", "ca.pem"], 2, "need --tls")
    expect(binary, ["--act_timeout_ms", "-5"], 2, "--act_timeout_ms must be >= 0")
    expect(binary, ["--server", ""], 2, "--server must not be empty")


def health_checks(binary):
    expect(binary, ["--timeout_ms", "abc"], 2, "Illegal value 'abc' specified for flag 'timeout_ms'")
    expect(binary, ["--timeout_ms", "0"], 2, "--timeout_ms needs an integer >= 1, got '0'")
    expect(binary, ["--wait_s=-1"], 2, "--wait_s needs a number >= 0")
    expect(binary, ["--quiet=maybe"], 2, "Illegal value 'maybe' specified for flag 'quiet'")
    expect(binary, ["--tls_cert", "c.pem"], 2, "--tls_cert and --tls_key go together")
    expect(binary, ["--target", ""], 2, "--target must not be empty")


def sim_checks(binary):
    expect(binary, ["--episodes", "0"], 2, "--episodes and --max_steps must be >= 1")
    expect(binary, ["--policy", "server", "--act_timeout_ms", "-1"], 2, "--act_timeout_ms must be >= 0")
    expect(binary, ["--server", "", "--connect_timeout_s", "1"], 2, "--server must not be empty")


def piper_checks(binary):
    expect(binary, [], 2, "--instruction is required")
    expect(binary, ["--instruction", "pick", "--tls_server_name", "x"], 2, "need --tls")
    expect(binary, ["--instruction", "pick", "--connect_timeout_s", "-1"], 2, "--connect_timeout_s must be >= 0")


CHECKS = {
    "stwam-server": server_checks,
    "stwam-loadgen": loadgen_checks,
    "stwam-health": health_checks,
    "stwam-sim": sim_checks,
    "stwam-piper": piper_checks,
    "stwam-bench": bench_checks,
    "stwam-train": train_checks,
    "stwam-act": act_checks,
}


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("name", choices=sorted(CHECKS))
    parser.add_argument("--binary", default="")
    a = parser.parse_args()
    if not a.binary:
        skip(f"{a.name} is not part of this build configuration")
    if not os.access(a.binary, os.X_OK):
        skip(f"{a.name} was not built ({a.binary} is missing)")
    check_help(a.name, a.binary)
    check_common_errors(a.binary)
    CHECKS[a.name](a.binary)
    print(f"PASSED: cli.{a.name}")


if __name__ == "__main__":
    main()
