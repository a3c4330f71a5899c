#!/usr/bin/env python3
"""Soak test: many sessions through stwam-loadgen against one stwam-server for a long time.

Starts stwam-server (the tiny preset unless --model_dir/--preset say otherwise), runs stwam-loadgen
with --sessions sessions for --duration_s, samples the server's resident memory from /proc every
--sample_s, and checks at the end:
  * zero errors (loadgen's count and every non-OK code in the server's stwam_requests_total),
  * p99 Act latency at most --max_p99_ms (a sanity bound; the measured value is reported),
  * resident memory flat after warm-up: RSS at the end at most max(--max_rss_growth_pct % of, and
    --max_rss_growth_mb above) the RSS when the warm-up (the first --warmup_fraction of the run) ended.
Writes rss.csv, rss.svg (RSS over time) and summary.md to --out, prints progress while it runs and
a summary at the end. Exit status 0 = all checks passed, 1 = a check failed, 2 = could not run.

  scripts/soak.py --build_dir=build/release --duration_s=3600 --sessions=64 --out=out/soak
"""
import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
import urllib.request


def rss_kib(pid):
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
    except OSError:
        return None
    return None


def scrape(port):
    """stwam_requests_total as {(rpc, code): count}."""
    out = {}
    try:
        text = urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5).read().decode()
    except OSError:
        return out
    for line in text.splitlines():
        if not line.startswith("stwam_requests_total{"):
            continue
        labels, value = line[len("stwam_requests_total{"):].rsplit("} ", 1)
        fields = dict(kv.split("=", 1) for kv in labels.split(","))
        out[(fields["rpc"].strip('"'), fields["code"].strip('"'))] = float(value)
    return out


def write_svg(path, samples, warmup_end_s):
    """A plain line chart of RSS (MiB) over time, no plotting library needed."""
    w, h, pad = 720, 300, 50
    ts = [t for t, _ in samples]
    rs = [r / 1024.0 for _, r in samples]
    t_max = max(ts[-1], 1e-9)
    r_lo, r_hi = min(rs) * 0.95, max(rs) * 1.05 + 1e-9

    def xy(t, r):
        return pad + (w - 2 * pad) * t / t_max, h - pad - (h - 2 * pad) * (r - r_lo) / (r_hi - r_lo)

    pts = " ".join("%.1f,%.1f" % xy(t, r) for t, r in zip(ts, rs))
    wx, _ = xy(warmup_end_s, r_lo)
    with open(path, "w") as f:
        f.write(f'<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" font-family="sans-serif" '
                f'font-size="12">\n<rect width="{w}" height="{h}" fill="white"/>\n'
                f'<text x="{w / 2}" y="20" text-anchor="middle">stwam-server resident memory (MiB) over time (s)'
                f'</text>\n<line x1="{pad}" y1="{h - pad}" x2="{w - pad}" y2="{h - pad}" stroke="black"/>\n'
                f'<line x1="{pad}" y1="{pad}" x2="{pad}" y2="{h - pad}" stroke="black"/>\n'
                f'<line x1="{wx:.1f}" y1="{pad}" x2="{wx:.1f}" y2="{h - pad}" stroke="gray" stroke-dasharray="4"/>\n'
                f'<text x="{wx + 4:.1f}" y="{pad + 12}" fill="gray">end of warm-up</text>\n'
                f'<text x="{pad - 4}" y="{h - pad}" text-anchor="end">{r_lo:.0f}</text>\n'
                f'<text x="{pad - 4}" y="{pad + 4}" text-anchor="end">{r_hi:.0f}</text>\n'
                f'<text x="{w - pad}" y="{h - pad + 16}" text-anchor="end">{t_max:.0f}</text>\n'
                f'<polyline fill="none" stroke="steelblue" stroke-width="2" points="{pts}"/>\n</svg>\n')


def main():
    here = os.path.dirname(os.path.abspath(__file__))
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--build_dir", default=os.path.join(here, "..", "build", "release"))
    p.add_argument("--server_binary", default="")
    p.add_argument("--loadgen_binary", default="")
    p.add_argument("--preset", default="tiny")
    p.add_argument("--model_dir", default="")
    p.add_argument("--server_flags", default="--max_batch_size=16 --max_sessions=128",
                   help="extra stwam-server flags (space separated)")
    p.add_argument("--sessions", type=int, default=64)
    p.add_argument("--duration_s", type=float, default=600)
    p.add_argument("--warmup_fraction", type=float, default=0.25)
    p.add_argument("--sample_s", type=float, default=1.0)
    p.add_argument("--max_p99_ms", type=float, default=60000)
    p.add_argument("--max_rss_growth_pct", type=float, default=10)
    p.add_argument("--max_rss_growth_mb", type=float, default=32)
    p.add_argument("--encoding", default="jpeg")
    p.add_argument("--out", default="")
    a = p.parse_args()

    server_bin = a.server_binary or os.path.join(a.build_dir, "server", "stwam-server")
    loadgen_bin = a.loadgen_binary or os.path.join(a.build_dir, "server", "stwam-loadgen")
    for b in (server_bin, loadgen_bin):
        if not os.access(b, os.X_OK):
            print(f"soak: {b} is missing (build it first)", file=sys.stderr)
            return 2
    out = a.out or tempfile.mkdtemp(prefix="stwam-soak-")
    os.makedirs(out, exist_ok=True)
    port_file = os.path.join(out, "ports.json")
    if os.path.exists(port_file):
        os.remove(port_file)
    model = ["--model_dir=" + a.model_dir] if a.model_dir else ["--preset=" + a.preset]
    server_log = open(os.path.join(out, "server.log"), "w")
    server = subprocess.Popen([server_bin, *model, "--listen=127.0.0.1:0", "--metrics_listen=127.0.0.1:0",
                               "--port_file=" + port_file, *a.server_flags.split()],
                              stdout=server_log, stderr=subprocess.STDOUT)
    try:
        ports = None
        for _ in range(1200):
            if server.poll() is not None:
                print(f"soak: the server exited with {server.returncode}; see {out}/server.log", file=sys.stderr)
                return 2
            if os.path.exists(port_file):
                ports = json.load(open(port_file))
                break
            time.sleep(0.1)
        if not ports:
            print("soak: the server never wrote its ports", file=sys.stderr)
            return 2
        for _ in range(6000):  # The model loads and warms up (health NOT_SERVING) before this line.
            if "SERVING (" in open(os.path.join(out, "server.log")).read() or server.poll() is not None:
                break
            time.sleep(0.1)
        if server.poll() is not None:
            print(f"soak: the server exited with {server.returncode}; see {out}/server.log", file=sys.stderr)
            return 2
        target = f"127.0.0.1:{ports['grpc_port']}"
        print(f"soak: server pid {server.pid} on {target}; {a.sessions} sessions for {a.duration_s:.0f} s "
              f"(warm-up {a.warmup_fraction * 100:.0f}%), output in {out}", flush=True)
        loadgen_out = open(os.path.join(out, "loadgen.json"), "w")
        loadgen_log = open(os.path.join(out, "loadgen.log"), "w")
        loadgen = subprocess.Popen([loadgen_bin, "--server=" + target, f"--sessions={a.sessions}",
                                    f"--duration_s={a.duration_s}", "--warmup_s=0", "--json",
                                    "--encoding=" + a.encoding],
                                   stdout=loadgen_out, stderr=loadgen_log)
        samples = []  # (seconds since start, RSS KiB)
        t0 = time.monotonic()
        next_report = 0.0
        while loadgen.poll() is None:
            t = time.monotonic() - t0
            r = rss_kib(server.pid)
            if r is not None:
                samples.append((t, r))
            if t >= next_report:
                req = scrape(ports["metrics_port"])
                total = sum(req.values())
                bad = sum(v for (rpc, code), v in req.items() if code != "OK")
                pct = min(100.0, 100.0 * t / max(a.duration_s, 1e-9))
                print(f"[{pct:5.1f}%] t={t:6.0f}s  RSS {r / 1024 if r else 0:7.1f} MiB  requests {total:9.0f}  "
                      f"non-OK {bad:.0f}", flush=True)
                next_report = t + max(10.0, a.duration_s / 20)
            time.sleep(a.sample_s)
        loadgen_out.close()
        loadgen_log.close()
        requests = scrape(ports["metrics_port"])
        final_rss = rss_kib(server.pid)
        if final_rss is not None:
            samples.append((time.monotonic() - t0, final_rss))
        server.send_signal(signal.SIGTERM)
        server_rc = server.wait(timeout=120)
    finally:
        if server.poll() is None:
            server.kill()
        server_log.close()

    try:
        result = json.load(open(os.path.join(out, "loadgen.json")))
    except (OSError, ValueError):
        print(f"soak: stwam-loadgen produced no result (exit {loadgen.returncode}); see {out}/loadgen.log",
              file=sys.stderr)
        return 2
    if not samples:
        print("soak: no RSS samples", file=sys.stderr)
        return 2
    with open(os.path.join(out, "rss.csv"), "w") as f:
        f.write("seconds,rss_kib\n")
        for t, r in samples:
            f.write(f"{t:.2f},{r}\n")
    warmup_end = a.warmup_fraction * samples[-1][0]
    after = [r for t, r in samples if t >= warmup_end]
    rss_warm = after[0]
    rss_end = samples[-1][1]
    rss_peak = max(after)
    growth_kib = rss_end - rss_warm
    allowed_kib = max(a.max_rss_growth_pct / 100.0 * rss_warm, a.max_rss_growth_mb * 1024)
    write_svg(os.path.join(out, "rss.svg"), samples, warmup_end)

    non_ok = {f"{rpc} {code}": v for (rpc, code), v in requests.items() if code != "OK" and v > 0}
    total_requests = sum(requests.values())
    p99 = result["latency_ms"]["p99"]
    checks = [
        ("zero loadgen errors", result["errors"] == 0, f"{result['errors']} errors {result.get('error_kinds', {})}"),
        ("zero non-OK server responses", not non_ok, json.dumps(non_ok) if non_ok else "none"),
        (f"p99 <= {a.max_p99_ms:.0f} ms", p99 <= a.max_p99_ms, f"p99 {p99:.1f} ms"),
        ("RSS flat after warm-up", growth_kib <= allowed_kib,
         f"{rss_warm / 1024:.1f} -> {rss_end / 1024:.1f} MiB (+{growth_kib / 1024:.1f}, allowed "
         f"+{allowed_kib / 1024:.1f}; peak {rss_peak / 1024:.1f})"),
        ("server drained and exited 0 on SIGTERM", server_rc == 0, f"exit {server_rc}"),
    ]
    lines = [
        "# stwam-server soak",
        "",
        f"- model: {result['model']} on {result['device']}; {result['sessions']} sessions, "
        f"{result['duration_s']:.0f} s, {result['encoding']} images",
        f"- requests (server side, all RPCs): {total_requests:.0f}; chunks {result['chunks']} "
        f"({result['chunks_per_s']:.2f}/s), frames {result['frames_per_s']:.1f}/s, mean batch "
        f"{result['batch_size_mean']:.2f}",
        f"- Act latency ms: p50 {result['latency_ms']['p50']:.1f}, p90 {result['latency_ms']['p90']:.1f}, "
        f"p99 {p99:.1f}, max {result['latency_ms']['max']:.1f}",
        f"- RSS: start {samples[0][1] / 1024:.1f} MiB, after warm-up {rss_warm / 1024:.1f}, end "
        f"{rss_end / 1024:.1f}, peak {rss_peak / 1024:.1f} (rss.csv, rss.svg)",
        "",
        "| check | result | detail |",
        "|---|---|---|",
    ] + [f"| {name} | {'pass' if ok else 'FAIL'} | {detail} |" for name, ok, detail in checks]
    summary = "\n".join(lines) + "\n"
    with open(os.path.join(out, "summary.md"), "w") as f:
        f.write(summary)
    print(summary)
    return 0 if all(ok for _, ok, _ in checks) else 1


if __name__ == "__main__":
    sys.exit(main())
