#!/usr/bin/env python3
"""Static checks of the deployment files (ctest label `unit`). Usage: config_check.py CHECK

  promtool-config  promtool check config on both Prometheus configurations (with their rule files)
  promtool-rules   promtool check rules deploy/prometheus/alerts.yml + promtool test rules alerts_test.yml
  yaml             every YAML file under deploy/ and docker/ parses (multi-document), the k8s objects
                   have apiVersion/kind/metadata.name, the embedded Envoy config parses and hashes on
                   x-stwam-session, compose names its services
  dashboard        the Grafana dashboard JSON loads, has unique panel ids and Prometheus targets
  metric-names     every stwam_* metric used by the rules and the dashboard exists in server/metrics.cc
  nginx-config     nginx -t accepts the rendered deploy/nginx/stwam-proxy.conf.template
"""

import glob
import json
import os
import re
import shutil
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import deploy_lib as d  # noqa: E402

PROM_DIR = d.source("deploy", "prometheus")


def promtool_config():
    promtool = d.require_tool("promtool", "prometheus")
    for cfg in ("prometheus-k8s.yml", "prometheus-compose.yml"):
        rc, out, err = d.run([promtool, "check", "config", os.path.join(PROM_DIR, cfg)], 60)
        print(out + err)
        d.check(rc == 0, f"promtool check config {cfg} failed")
        # The rule file must have been found and checked, not silently skipped.
        d.check("SUCCESS: 1 rule files found" in out + err, f"{cfg}: alerts.yml was not loaded")


def promtool_rules():
    promtool = d.require_tool("promtool", "prometheus")
    rc, out, err = d.run([promtool, "check", "rules", os.path.join(PROM_DIR, "alerts.yml")], 60)
    print(out + err)
    d.check(rc == 0, "promtool check rules alerts.yml failed")
    # promtool resolves rule_files relative to the working directory.
    rc, out, err = d.run(["sh", "-c", f"cd '{PROM_DIR}' && '{promtool}' test rules alerts_test.yml"], 60)
    print(out + err)
    d.check(rc == 0, "promtool test rules alerts_test.yml failed")


def load_yaml_module():
    try:
        import yaml  # noqa: PLC0415
    except ImportError:
        d.skip(f"PyYAML is not available to {sys.executable}; install Debian's 'python3-yaml'")
    return yaml


def yaml_files():
    files = []
    for top in ("deploy", "docker"):
        for ext in ("yml", "yaml"):
            files += glob.glob(d.source(top, "**", f"*.{ext}"), recursive=True)
    return sorted(set(files))


def check_yaml():
    yaml = load_yaml_module()
    files = yaml_files()
    d.check(len(files) >= 8, f"expected the deploy/ and docker/ YAML files, found {files}")
    kinds = {}
    for path in files:
        rel = os.path.relpath(path, d.SOURCE_DIR)
        try:
            with open(path) as f:
                docs = [x for x in yaml.safe_load_all(f) if x is not None]
        except yaml.YAMLError as e:
            d.fail(f"{rel}: {e}")
        d.check(docs, f"{rel}: empty")
        print(f"{rel}: {len(docs)} document(s)")
        if "/k8s/" in path:
            for doc in docs:
                for key in ("apiVersion", "kind", "metadata"):
                    d.check(key in doc, f"{rel}: a document without '{key}'")
                d.check(doc["metadata"].get("name"), f"{rel}: a {doc['kind']} without metadata.name")
                kinds.setdefault(doc["kind"], []).append(doc["metadata"]["name"])
                if doc["kind"] == "ConfigMap" and "envoy.yaml" in doc.get("data", {}):
                    envoy = yaml.safe_load(doc["data"]["envoy.yaml"])
                    text = json.dumps(envoy)
                    d.check('"header_name": "x-stwam-session"' in text, "envoy.yaml does not hash on x-stwam-session")
                    d.check('"lb_policy": "RING_HASH"' in text, "envoy.yaml does not use RING_HASH")
                if doc["kind"] == "Deployment" and doc["metadata"]["name"] == "stwam-server":
                    c = doc["spec"]["template"]["spec"]["containers"][0]
                    d.check("grpc" in c["readinessProbe"], "stwam-server readiness probe is not a gRPC probe")
                    d.check("stwam-health" in " ".join(c["livenessProbe"]["exec"]["command"]),
                            "stwam-server liveness probe does not run stwam-health")
                    d.check(c["resources"]["limits"].get("nvidia.com/gpu") == 1, "stwam-server asks for no GPU")
        if os.path.basename(path) == "compose.yaml":
            d.check({"stwam-server", "prometheus", "grafana"} <= set(docs[0]["services"]),
                    f"{rel}: services are {sorted(docs[0]['services'])}")
    print("k8s objects:", kinds)
    d.check("Deployment" in kinds and "Service" in kinds, "deploy/k8s lacks a Deployment or a Service")
    headless = False
    for path in glob.glob(d.source("deploy", "k8s", "*.yaml")):
        with open(path) as f:
            for doc in yaml.safe_load_all(f):
                if doc and doc["kind"] == "Service" and doc["spec"].get("clusterIP") == "None":
                    headless = True
    d.check(headless, "deploy/k8s has no headless Service")


def dashboard_path():
    return d.source("deploy", "grafana", "stwam-dashboard.json")


def dashboard_exprs(dash):
    exprs = []
    for p in dash["panels"]:
        for t in p.get("targets", []):
            exprs.append(t["expr"])
    return exprs


def check_dashboard():
    with open(dashboard_path()) as f:
        dash = json.load(f)
    d.check(dash.get("uid") and dash.get("title"), "dashboard without uid/title")
    ids = [p["id"] for p in dash["panels"]]
    d.check(len(ids) == len(set(ids)), f"duplicate panel ids: {ids}")
    panels = [p for p in dash["panels"] if p["type"] != "row"]
    d.check(len(panels) >= 8, f"only {len(panels)} panels")
    for p in panels:
        d.check(p.get("targets"), f"panel '{p['title']}' has no targets")
        d.check(p["datasource"]["type"] == "prometheus", f"panel '{p['title']}' is not a Prometheus panel")
    exprs = " ".join(dashboard_exprs(dash))
    for needed in ("stwam_inference_duration_seconds_bucket", "stwam_batch_size", "stwam_sessions_active",
                   "stwam_requests_total", "stwam_request_duration_seconds_bucket"):
        d.check(needed in exprs, f"the dashboard does not show {needed}")
    titles = [p["title"] for p in panels]
    print(f"{len(panels)} panels: {titles}")


def exported_metrics():
    with open(d.source("server", "metrics.cc")) as f:
        names = set(re.findall(r'\.Name\("(stwam_[a-z0-9_]+)"\)', f.read()))
    d.check(len(names) >= 10, f"found only {sorted(names)} in server/metrics.cc")
    histograms = {"stwam_request_duration_seconds", "stwam_inference_duration_seconds", "stwam_queue_duration_seconds",
                  "stwam_batch_size", "stwam_history_encode_duration_seconds"} & names
    valid = set(names)
    for h in histograms:
        valid |= {h + "_bucket", h + "_sum", h + "_count"}
    return valid


def check_metric_names():
    yaml = load_yaml_module()
    valid = exported_metrics()
    used = {}
    with open(os.path.join(PROM_DIR, "alerts.yml")) as f:
        rules = yaml.safe_load(f)
    for g in rules["groups"]:
        for r in g["rules"]:
            used[r.get("alert") or r.get("record")] = r["expr"]
    with open(dashboard_path()) as f:
        for i, e in enumerate(dashboard_exprs(json.load(f))):
            used[f"dashboard expr {i}"] = e
    bad = []
    for where, expr in used.items():
        for name in re.findall(r"\b(stwam_[a-z0-9_]+)", expr):
            if name not in valid:
                bad.append(f"{where}: {name}")
    print(f"{len(used)} expressions checked against {len(valid)} exported series names")
    d.check(not bad, "unknown metric names (not in server/metrics.cc): " + ", ".join(bad))


def render_nginx(listen, upstreams):
    with open(d.source("deploy", "nginx", "stwam-proxy.conf.template")) as f:
        text = f.read()
    servers = "\n".join(f"    server {u} max_fails=0;" for u in upstreams)
    # Placeholders in comments (the template documents them) stay as they are.
    return "\n".join(l if l.lstrip().startswith("#") else l.replace("@LISTEN@", listen).replace("@UPSTREAMS@", servers)
                     for l in text.split("\n"))


def check_nginx():
    nginx = d.require_tool("nginx", "nginx")
    work = d.temp_dir("nginx-t")
    conf = os.path.join(work, "nginx.conf")
    with open(conf, "w") as f:
        f.write(render_nginx(f"unix:{work}/proxy.sock", ["127.0.0.1:50051", "127.0.0.1:50052"]))
    rc, out, err = d.run([nginx, "-t", "-p", work, "-c", conf], 30)
    print(out + err)
    d.check(rc == 0, "nginx -t rejected the rendered deploy/nginx/stwam-proxy.conf.template")


CHECKS = {
    "promtool-config": promtool_config,
    "promtool-rules": promtool_rules,
    "yaml": check_yaml,
    "dashboard": check_dashboard,
    "metric-names": check_metric_names,
    "nginx-config": check_nginx,
}

if __name__ == "__main__":
    if len(sys.argv) != 2 or sys.argv[1] not in CHECKS:
        print(__doc__)
        sys.exit(2)
    CHECKS[sys.argv[1]]()
    print(f"PASSED: {sys.argv[1]}")
