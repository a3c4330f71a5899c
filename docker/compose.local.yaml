# Override of compose.yaml for a Docker host without a registry (Debian's docker.io and
# docker-compose 1.29; scripts/docker-compose-check.sh runs it): Prometheus built from Debian's
# `prometheus` package instead of the prom/prometheus image, and Grafana left out (no image without a
# registry; `--profile grafana` brings it back where grafana/grafana can be pulled). Everything else,
# the project network and Prometheus scraping stwam-server:9090 by name included, is compose.yaml's.
#   docker-compose -p stwam-serve -f docker/compose.yaml -f docker/compose.local.yaml up -d
services:
  prometheus:
    build:
      context: ..
      dockerfile: docker/Dockerfile.prometheus
      network: host  # apt-get on a daemon without the default bridge.
    image: stwam-prometheus:debian12

  grafana:
    profiles: [grafana]
