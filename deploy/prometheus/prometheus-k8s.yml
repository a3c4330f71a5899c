# Prometheus scrape configuration for the Kubernetes deployment (deploy/k8s). Targets come from DNS:
# the headless Service `stwam-server-metrics` publishes every stwam-server pod, ready or not (so a
# replica whose model is not ready is still scraped and StwamModelNotReady can fire), and
# `stwam-proxy-admin` every Envoy pod. DNS discovery needs no RBAC and works with every Prometheus
# build (Debian's package, which CI uses for `promtool check config`, has no Kubernetes discovery;
# with a Prometheus that has it, kubernetes_sd_configs role: pod with the same port names works too).
# Load it as a ConfigMap together with alerts.yml, e.g.
#   kubectl -n monitoring create configmap prometheus-stwam \
#     --from-file=prometheus.yml=deploy/prometheus/prometheus-k8s.yml --from-file=deploy/prometheus/alerts.yml
global:
  scrape_interval: 15s
  evaluation_interval: 30s

rule_files:
  - alerts.yml

scrape_configs:
  - job_name: stwam-server
    dns_sd_configs:
      - names: [stwam-server-metrics.stwam.svc.cluster.local]
        type: A
        port: 9090
        refresh_interval: 15s

  - job_name: stwam-proxy
    metrics_path: /stats/prometheus
    dns_sd_configs:
      - names: [stwam-proxy-admin.stwam.svc.cluster.local]
        type: A
        port: 9901
        refresh_interval: 30s
