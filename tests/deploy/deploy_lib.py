"""Helpers for the deployment tests (tests/deploy/*.py, run by ctest; standard library only).

Paths come from the environment that tests/CMakeLists.txt sets: STWAM_SOURCE_DIR, STWAM_SERVER_BINARY,
STWAM_LOADGEN_BINARY, STWAM_HEALTH_BINARY. A test that lacks a tool calls skip(), which exits with
SKIP_CODE (ctest's SKIP_RETURN_CODE) after printing why. Every wait has a timeout; every process a
test starts is killed when the test exits.
"""

import atexit
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import urllib.parse
import urllib.request

SKIP_CODE = 77

SOURCE_DIR = os.environ.get("STWAM_SOURCE_DIR", os.path.abspath(os.path.join(os.path.dirname(__file__), "..", "..")))

_procs = []


def log(msg):
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)


def skip(why):
    print(f"SKIPPED: {why}", flush=True)
    sys.exit(SKIP_CODE)


def fail(why):
    print(f"FAILED: {why}", flush=True)
    sys.exit(1)


def check(cond, why):
    if not cond:
        fail(why)


def source(*parts):
    return os.path.join(SOURCE_DIR, *parts)


def require_tool(name, package):
    path = shutil.which(name) or next((p for p in (f"/usr/bin/{name}", f"/usr/sbin/{name}") if os.access(p, os.X_OK)), None)
    if not path:
        skip(f"'{name}' not found; install Debian's '{package}' package (scripts/setup-debian.sh does)")
    return path


def require_binary(env_name):
    path = os.environ.get(env_name, "")
    if not path or not os.access(path, os.X_OK):
        skip(f"{env_name} is not set or not executable ('{path}'): this build has no such binary")
    return path


def temp_dir(tag):
    d = tempfile.mkdtemp(prefix=f"stwam-deploy-{tag}-")
    os.chmod(d, 0o755)  # nginx workers drop root privileges and must reach their temp folders.
    atexit.register(shutil.rmtree, d, True)
    return d


def _kill_all():
    for p in reversed(_procs):
        if p.poll() is None:
            try:
                os.killpg(p.pid, signal.SIGKILL)
            except OSError:
                pass
            p.wait()


atexit.register(_kill_all)
signal.signal(signal.SIGTERM, lambda *_: sys.exit(1))  # ctest's timeout: still clean up.


def start(args, log_path):
    """Starts a process in its own process group, stdout+stderr to log_path; killed at exit."""
    out = open(log_path, "wb")
    p = subprocess.Popen(args, stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, start_new_session=True)
    _procs.append(p)
    return p


def read(path, limit=20000):
    try:
        with open(path, "r", errors="replace") as f:
            text = f.read()
        return text[-limit:]
    except OSError:
        return ""


def run(args, timeout):
    """Runs to completion; returns (rc, stdout, stderr). A timeout is a test failure."""
    try:
        r = subprocess.run(args, capture_output=True, text=True, timeout=timeout, stdin=subprocess.DEVNULL)
    except subprocess.TimeoutExpired:
        fail(f"timed out after {timeout} s: {' '.join(args)}")
    return r.returncode, r.stdout, r.stderr


def wait_for(what, fn, timeout, interval=0.2):
    """Polls fn() until it returns something truthy; fails after the timeout."""
    deadline = time.monotonic() + timeout
    last = None
    while time.monotonic() < deadline:
        try:
            last = fn()
        except Exception as e:  # noqa: BLE001 - report the last error on timeout.
            last = None
            err = e
        else:
            err = None
        if last:
            return last
        time.sleep(interval)
    fail(f"timed out after {timeout} s waiting for {what}" + (f" (last error: {err})" if err else ""))


def http_get(url, timeout=5):
    with urllib.request.urlopen(url, timeout=timeout) as r:
        return r.read().decode()


class Server:
    """A `stwam-server --preset tiny` on 127.0.0.1 with ephemeral gRPC and metrics ports."""

    def __init__(self, name, workdir, extra_args=()):
        self.name = name
        self.port_file = os.path.join(workdir, f"{name}.ports.json")
        self.log_path = os.path.join(workdir, f"{name}.log")
        self.proc = start([require_binary("STWAM_SERVER_BINARY"), "--preset=tiny", "--listen=127.0.0.1:0",
                           "--metrics_listen=127.0.0.1:0", f"--port_file={self.port_file}", "--num_threads=1",
                           *extra_args], self.log_path)
        self.grpc_port = self.metrics_port = 0

    def wait_ports(self, timeout=60):
        def ports():
            if self.proc.poll() is not None:
                fail(f"{self.name} exited with {self.proc.returncode}:\n{read(self.log_path)}")
            with open(self.port_file) as f:
                j = json.load(f)
            return j if j.get("grpc_port") else None
        j = wait_for(f"{self.name}'s port file", ports, timeout)
        self.grpc_port, self.metrics_port = j["grpc_port"], j["metrics_port"]
        return self

    def wait_serving(self, timeout=120):
        health = require_binary("STWAM_HEALTH_BINARY")
        rc, out, err = run([health, f"--target={self.address}", f"--wait_s={timeout}", "--timeout_ms=2000"],
                           timeout + 30)
        check(rc == 0, f"{self.name} not SERVING (stwam-health rc {rc}: {out}{err}):\n{read(self.log_path)}")
        return self

    @property
    def address(self):
        return f"127.0.0.1:{self.grpc_port}"

    def metrics(self):
        """/metrics as {'name{labels}': value}."""
        out = {}
        for line in http_get(f"http://127.0.0.1:{self.metrics_port}/metrics").splitlines():
            if line and not line.startswith("#"):
                key, _, value = line.rpartition(" ")
                out[key] = float(value)
        return out


def metric(samples, name, **labels):
    """Sum of the samples of `name` whose labels include `labels`."""
    total = 0.0
    for key, value in samples.items():
        m = re.match(r"^([a-zA-Z_:][a-zA-Z0-9_:]*)(\{(.*)\})?$", key)
        if not m or m.group(1) != name:
            continue
        have = dict(re.findall(r'(\w+)="((?:[^"\\]|\\.)*)"', m.group(3) or ""))
        if all(have.get(k) == v for k, v in labels.items()):
            total += value
    return total


def loadgen(target, extra_args, timeout):
    """Runs stwam-loadgen --json; returns (rc, parsed JSON)."""
    rc, out, err = run([require_binary("STWAM_LOADGEN_BINARY"), f"--server={target}", "--json", *extra_args], timeout)
    line = next((l for l in reversed(out.splitlines()) if l.startswith("{")), None)
    check(line is not None, f"stwam-loadgen printed no JSON (rc {rc}):\n{out}\n{err}")
    return rc, json.loads(line)


def quote(q):
    return urllib.parse.quote(q, safe="")
