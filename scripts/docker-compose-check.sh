#!/usr/bin/env bash
# Runs docker/compose.yaml with the docker/compose.local.yaml override: stwam-server (the
# CPU image) and Prometheus built from Debian's package, on the compose project's own network.
# Checks that the server turns healthy, that Prometheus scrapes it by name (target up, the recording
# rules of alerts.yml evaluated, and the Act requests of a short stwam-loadgen run counted), then takes
# the stack down. Grafana stays out (no image without a registry), and so does the GPU service.
# The checks run inside the containers (docker exec): the host sends no traffic into the network.
#
#   scripts/docker-compose-check.sh        (or STAGES=compose scripts/test.sh)
#
# Needs root, Debian's docker.io and docker-compose, and the host ports 50051, 9091 and 9092 free
# (compose.yaml publishes them).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
. scripts/docker-lib.sh

OUT="$ROOT/build/docker/compose"
PROJECT=stwam-serve-check
mkdir -p "$OUT"
compose() { docker-compose -p "$PROJECT" -f docker/compose.yaml -f docker/compose.local.yaml "$@"; }

start=$(date +%s)
step_start=$start
step() {
  local now
  now=$(date +%s)
  echo "[compose-check] $1: $((now - step_start)) s"
  step_start=$now
}
fail() {
  echo "[compose-check] FAILED: $*" >&2
  compose logs --tail 30 >&2 || true
  exit 1
}

command -v docker-compose >/dev/null || { echo "[compose-check] apt-get install docker-compose" >&2; exit 1; }
for port in 50051 9091 9092; do
  if ss -Hltn "sport = :$port" | grep -q .; then
    echo "[compose-check] port $port is in use on this host" >&2
    exit 1
  fi
done

docker_ensure_daemon "$ROOT/build/docker/dockerd.log"
docker_ensure_debian_image 12
docker build --cpu-shares=256 --network=host -f docker/Dockerfile.cpu -t stwam-serve:cpu . >"$OUT/build-cpu.log" 2>&1 \
  || fail "docker build stwam-serve:cpu (log: $OUT/build-cpu.log)"
docker build --cpu-shares=256 --network=host -f docker/Dockerfile.prometheus -t stwam-prometheus:debian12 . \
  >"$OUT/build-prometheus.log" 2>&1 || fail "docker build stwam-prometheus:debian12 (log: $OUT/build-prometheus.log)"
echo "[compose-check] stwam-prometheus:debian12: $(($(docker image inspect -f '{{.Size}}' stwam-prometheus:debian12) / 1000000)) MB"
step "images"

trap 'compose down -v >/dev/null 2>&1 || true' EXIT
compose up -d --no-build stwam-server prometheus
server=$(compose ps -q stwam-server)
health=""
for _ in $(seq 300); do
  health=$(docker inspect -f '{{.State.Health.Status}}' "$server")
  [ "$health" = healthy ] && break
  sleep 1
done
[ "$health" = healthy ] || fail "stwam-server is '$health'"
step "stack up, stwam-server healthy"

docker exec "$server" stwam-loadgen --server=127.0.0.1:50051 --sessions=2 --duration_s=5 --warmup_s=0 --json \
  >"$OUT/loadgen.json" || fail "stwam-loadgen in the server container"
step "stwam-loadgen"

prometheus=$(compose ps -q prometheus)
query() { docker exec "$prometheus" promtool query instant http://127.0.0.1:9090 "$1" 2>/dev/null; }
chunks=$(python3 -c 'import json, sys; print(json.load(open(sys.argv[1]))["chunks"])' "$OUT/loadgen.json")
up="" acts="" record=""
for _ in $(seq 45); do
  up=$(query 'up{job="stwam-server"}' | sed -n 's/.* => \([0-9.]*\) @.*/\1/p')
  acts=$(query 'sum(stwam_requests_total{job="stwam-server",rpc="Act",code="OK"})' | sed -n 's/.* => \([0-9.]*\) @.*/\1/p')
  record=$(query 'stwam:act_requests:rate5m' | sed -n 's/.* => \([0-9.e+-]*\) @.*/\1/p' | head -1)
  if [ "$up" = 1 ] && [ -n "$acts" ] && [ "${acts%.*}" -ge "$chunks" ] && [ -n "$record" ]; then break; fi
  sleep 2
done
echo "[compose-check] Prometheus: up{job=\"stwam-server\"} = ${up:-none}, Act OK = ${acts:-none} (stwam-loadgen: $chunks chunks), stwam:act_requests:rate5m = ${record:-none}"
[ "$up" = 1 ] || fail "Prometheus does not scrape stwam-server"
[ -n "$acts" ] && [ "${acts%.*}" -ge "$chunks" ] || fail "Prometheus has ${acts:-no} Act requests, stwam-loadgen made $chunks"
[ -n "$record" ] || fail "the recording rules of alerts.yml were not evaluated"
step "Prometheus scrapes the server"

compose down -v >/dev/null 2>&1
trap - EXIT
step "stack down"
echo "[compose-check] PASSED in $(($(date +%s) - start)) s (Grafana and the GPU service not run)"
