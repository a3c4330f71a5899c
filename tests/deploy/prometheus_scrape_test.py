#!/usr/bin/env python3
"""A real Prometheus scrapes a running stwam-server (ctest label `integration`).

Starts `stwam-server --preset tiny` and Prometheus (Debian's package) on ephemeral ports, with the
repository's alert rules loaded, runs stwam-loadgen against the server, then reads the Act latency
histogram back through Prometheus' HTTP API: the scraped count must equal the number of chunks the
load generator received, the +Inf bucket must equal the count, and histogram_quantile must give a
latency. Also checks that the target is up and that the alert rules load and evaluate cleanly.
"""

import json
import math
import os
import re
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import deploy_lib as d  # noqa: E402


def main():
    prometheus = d.require_tool("prometheus", "prometheus")
    d.require_binary("STWAM_SERVER_BINARY")
    d.require_binary("STWAM_LOADGEN_BINARY")
    d.require_binary("STWAM_HEALTH_BINARY")
    work = d.temp_dir("prometheus")

    server = d.Server("server", work).wait_ports()
    d.log(f"stwam-server: grpc {server.grpc_port}, metrics {server.metrics_port}")

    # The repository's rules next to a test config (rule_files are relative to the config file).
    with open(d.source("deploy", "prometheus", "alerts.yml")) as f, open(os.path.join(work, "alerts.yml"), "w") as g:
        g.write(f.read())
    with open(os.path.join(work, "prometheus.yml"), "w") as f:
        f.write(f"""global:
  scrape_interval: 1s
  scrape_timeout: 1s
  evaluation_interval: 1s
rule_files:
  - alerts.yml
scrape_configs:
  - job_name: stwam-server
    static_configs:
      - targets: ["127.0.0.1:{server.metrics_port}"]
""")
    prom_log = os.path.join(work, "prometheus.log")
    prom = d.start([prometheus, f"--config.file={work}/prometheus.yml", f"--storage.tsdb.path={work}/data",
                    "--web.listen-address=127.0.0.1:0", "--storage.tsdb.retention.time=1h"], prom_log)

    def prom_port():
        if prom.poll() is not None:
            d.fail(f"prometheus exited with {prom.returncode}:\n{d.read(prom_log)}")
        m = re.search(r'msg="Listening on" address=127\.0\.0\.1:(\d+)', d.read(prom_log))
        return int(m.group(1)) if m else None

    port = d.wait_for("Prometheus to listen", prom_port, 60)
    api = f"http://127.0.0.1:{port}/api/v1"
    d.log(f"prometheus: port {port}")
    d.wait_for("Prometheus to be ready", lambda: "Ready" in d.http_get(f"http://127.0.0.1:{port}/-/ready"), 60)

    def query(q):
        r = json.loads(d.http_get(f"{api}/query?query={d.quote(q)}"))
        d.check(r["status"] == "success", f"query {q} failed: {r}")
        return r["data"]["result"]

    def scalar(q):
        res = query(q)
        return float(res[0]["value"][1]) if res else None

    server.wait_serving()
    rc, lg = d.loadgen(server.address, ["--sessions=2", "--duration_s=4", "--warmup_s=0"], 120)
    d.log(f"loadgen: {lg['chunks']} chunks, {lg['errors']} errors, p50 {lg['latency_ms']['p50']:.1f} ms")
    d.check(rc == 0 and lg["errors"] == 0, f"loadgen failed (rc {rc}): {lg}")
    chunks = lg["chunks"]
    d.check(chunks > 0, "loadgen received no chunk")

    # Wait for a scrape after the traffic ended: the count read through Prometheus equals the client's.
    count_q = 'sum(stwam_request_duration_seconds_count{job="stwam-server", rpc="Act", code="OK"})'
    d.wait_for(f"{count_q} == {chunks}", lambda: scalar(count_q) == chunks, 30)
    inf = scalar('sum(stwam_request_duration_seconds_bucket{job="stwam-server", rpc="Act", code="OK", le="+Inf"})')
    d.check(inf == chunks, f"+Inf bucket {inf} != count {chunks}")
    buckets = query('stwam_request_duration_seconds_bucket{job="stwam-server", rpc="Act", code="OK"}')
    d.check(len(buckets) == 14, f"expected 13 bucket boundaries + +Inf, got {len(buckets)} series")
    p50 = scalar('histogram_quantile(0.5, sum by (le) (stwam_request_duration_seconds_bucket{rpc="Act", code="OK"}))')
    d.check(p50 is not None and math.isfinite(p50) and 0 < p50 <= 10, f"histogram_quantile p50 = {p50}")
    d.log(f"through Prometheus: Act count {chunks}, p50 {p50 * 1e3:.1f} ms (client p50 "
          f"{lg['latency_ms']['p50']:.1f} ms)")
    stage = scalar('sum(stwam_inference_duration_seconds_count{stage="total"})')
    d.check(stage is not None and stage > 0, f"no inference stage observations through Prometheus ({stage})")
    d.check(scalar('stwam_model_ready{job="stwam-server"}') == 1, "stwam_model_ready is not 1")
    d.check(scalar('up{job="stwam-server"}') == 1, "the scrape target is not up")

    # The repository's rules are loaded and the alerting group evaluates without errors.
    with open(os.path.join(work, "alerts.yml")) as f:
        want = len(re.findall(r"^\s*- (?:alert|record):", f.read(), re.M))

    def rules_ok():
        groups = json.loads(d.http_get(f"{api}/rules"))["data"]["groups"]
        rules = [r for g in groups for r in g["rules"]]
        alerting = [r for r in rules if r["type"] == "alerting"]
        return len(rules) == want and alerting and all(r["health"] == "ok" for r in alerting) and rules

    rules = d.wait_for("the alert rules to load and evaluate", rules_ok, 30)
    bad = [r["name"] for r in rules if r["health"] == "err"]
    d.check(not bad, f"rules in error: {bad}")
    firing = [r["name"] for r in rules if r["type"] == "alerting" and r["state"] == "firing"]
    d.log(f"{len(rules)} rules loaded; firing: {firing or 'none'}")
    print("PASSED: prometheus_scrape")


if __name__ == "__main__":
    main()
