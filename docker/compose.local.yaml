# Override of compose.yaml for a Docker host without a registry or a bridge network (Debian's
# docker.io, dockerd --bridge=none, docker-compose 1.29; scripts/docker-compose-check.sh runs it):
# Prometheus built from Debian's package instead of prom/prometheus, every service in the host's
# network namespace bound to loopback only, and Grafana left out (no image without a registry; run it
# with --profile grafana where grafana/grafana can be pulled).
#   docker-compose -p stwam-serve -f docker/compose.yaml -f docker/compose.local.yaml up -d
#   grpc: 127.0.0.1:50051   metrics: 127.0.0.1:9091/metrics   Prometheus: 127.0.0.1:9092
services:
  stwam-server:
    network_mode: host
    # Later flags win over the image's --listen/--metrics_listen.
    command: ["--preset=demo", "--log_format=json", "--listen=127.0.0.1:50051", "--metrics_listen=127.0.0.1:9091"]

  prometheus:
    build:
      context: ..
      dockerfile: docker/Dockerfile.prometheus
      network: host
    image: stwam-prometheus:debian12
    network_mode: host
    command:
      - --config.file=/etc/prometheus/prometheus-compose-local.yml
      - --storage.tsdb.path=/prometheus
      - --storage.tsdb.retention.time=7d
      - --web.listen-address=127.0.0.1:9092

  grafana:
    profiles: [grafana]
