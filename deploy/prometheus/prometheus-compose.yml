# Prometheus configuration for docker/compose.yaml: one stwam-server container, scraped by name.
# The compose file mounts this folder at /etc/prometheus. Checked in CI with `promtool check config`.
global:
  scrape_interval: 5s
  evaluation_interval: 30s

rule_files:
  - alerts.yml

scrape_configs:
  - job_name: stwam-server
    static_configs:
      - targets: ["stwam-server:9090"]
