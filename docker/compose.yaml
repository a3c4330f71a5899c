# stwam-server (CPU image, demo preset) + Prometheus (alert rules loaded) + Grafana (data source and
# dashboard provisioned). From the repository root (-p names the project; docker-compose 1.29 has no
# top-level `name:`):
#   docker compose -p stwam-serve -f docker/compose.yaml up --build
#   grpc: localhost:50051   metrics: localhost:9091/metrics   Prometheus: localhost:9092   Grafana: localhost:3000
# GPU instead of CPU: docker compose -p stwam-serve -f docker/compose.yaml --profile gpu up --build stwam-server-gpu prometheus grafana
# (set STWAM_MODEL_DIR to a model directory on the host). Without a registry or a bridge network:
# compose.local.yaml (scripts/docker-compose-check.sh). Not run in CI (no Docker there).

services:
  stwam-server:
    build:
      context: ..
      dockerfile: docker/Dockerfile.cpu
    image: stwam-serve:cpu
    command: ["--preset=demo", "--log_format=json"]
    ports:
      - "50051:50051"
      - "9091:9090"
    stop_grace_period: 45s  # > --drain_timeout_s (30)
    healthcheck:
      test: ["CMD", "/opt/stwam/bin/stwam-health", "--target=127.0.0.1:50051", "--timeout_ms=3000", "--quiet"]
      interval: 10s
      timeout: 5s
      start_period: 300s
      retries: 3
    restart: unless-stopped

  stwam-server-gpu:
    profiles: [gpu]
    build:
      context: ..
      dockerfile: docker/Dockerfile.cuda
    image: stwam-serve:cuda
    hostname: stwam-server  # Same scrape target as the CPU service.
    networks:
      default:
        aliases: [stwam-server]
    command: ["--model_dir=/models/stwam", "--device=cuda", "--dtype=bfloat16", "--log_format=json"]
    volumes:
      - "${STWAM_MODEL_DIR:-./models}:/models/stwam:ro"
    ports:
      - "50051:50051"
      - "9091:9090"
    stop_grace_period: 45s
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]
    restart: unless-stopped

  prometheus:
    image: prom/prometheus:v2.53.2
    command:
      - --config.file=/etc/prometheus/prometheus-compose.yml
      - --storage.tsdb.path=/prometheus
      - --storage.tsdb.retention.time=7d
    volumes:
      - ../deploy/prometheus:/etc/prometheus:ro
      - prometheus-data:/prometheus
    ports:
      - "9092:9090"
    restart: unless-stopped

  grafana:
    image: grafana/grafana:11.2.0
    environment:
      GF_AUTH_ANONYMOUS_ENABLED: "true"
      GF_AUTH_ANONYMOUS_ORG_ROLE: Viewer
      GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH: /var/lib/grafana/dashboards/stwam-dashboard.json
    volumes:
      - ./grafana/provisioning:/etc/grafana/provisioning:ro
      - ../deploy/grafana:/var/lib/grafana/dashboards:ro
      - grafana-data:/var/lib/grafana
    ports:
      - "3000:3000"
    depends_on:
      - prometheus
    restart: unless-stopped

volumes:
  prometheus-data:
  grafana-data:
