# Prometheus configuration for docker/compose.local.yaml: as prometheus-compose.yml, but the server
# shares the host's network namespace, so it is scraped on loopback. Checked with `promtool check config`.
global:
  scrape_interval: 5s
  evaluation_interval: 30s

rule_files:
  - alerts.yml

scrape_configs:
  - job_name: stwam-server
    static_configs:
      - targets: ["127.0.0.1:9091"]
