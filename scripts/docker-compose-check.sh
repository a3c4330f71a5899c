#!/usr/bin/env bash
# Runs docker/compose.yaml with the docker/compose.local.yaml override (issue 21): stwam-server (the
# CPU image) and Prometheus built from Debian's package, both on the host's loopback. Checks that the
# server turns healthy, that Prometheus loaded the alert rules and scrapes the server (target up,
# and the Act requests of a short stwam-loadgen run arrive in Prometheus), then takes the stack down.
# Grafana stays out (no image without a registry), and so does the GPU service.
#
#   scripts/docker-compose-check.sh        (or STAGES=compose scripts/test.sh)
#
# Needs root, Debian's docker.io and docker-compose, ports 50051, 9091 and 9092 free on loopback, and
# a host build with stwam-loadgen (BUILD_DIR, default build/ci; built when missing).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
. scripts/docker-lib.sh

BUILD_DIR=${BUILD_DIR:-build/ci}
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
LOADGEN="$BUILD_DIR/server/stwam-loadgen"
if [ ! -x "$LOADGEN" ]; then
  cmake -S . -B "$BUILD_DIR" -G Ninja -DCMAKE_BUILD_TYPE=Release >/dev/null
  nice -n 10 cmake --build "$BUILD_DIR" --target stwam-loadgen
fi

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

"$LOADGEN" --target=127.0.0.1:50051 --sessions=2 --duration_s=5 --warmup_s=0 --json >"$OUT/loadgen.json" \
  || fail "stwam-loadgen against the compose server"
step "stwam-loadgen"

python3 - "$OUT/loadgen.json" <<'EOF' || fail "Prometheus"
import json, sys, time, urllib.parse, urllib.request
lg = json.loads(open(sys.argv[1]).read().strip().splitlines()[-1])
def api(path):
    return json.load(urllib.request.urlopen("http://127.0.0.1:9092/api/v1/" + path, timeout=10))["data"]
def query(q):
    r = api("query?query=" + urllib.parse.quote(q))["result"]
    return float(r[0]["value"][1]) if r else None
rules = sum(len(g["rules"]) for g in api("rules")["groups"])
assert rules > 0, "no alert rules loaded"
acts = None
deadline = time.time() + 60
while time.time() < deadline:
    targets = api("targets")["activeTargets"]
    up = [t for t in targets if t["labels"].get("job") == "stwam-server" and t["health"] == "up"]
    acts = query('sum(stwam_requests_total{job="stwam-server",rpc="Act",code="OK"})')
    if up and acts is not None and acts >= lg["chunks"]:
        break
    time.sleep(2)
assert up, f"stwam-server target not up: {targets}"
print(f"[compose-check] Prometheus: target {up[0]['scrapeUrl']} up, {rules} alert rules loaded, "
      f"Act OK in Prometheus {acts:.0f} (stwam-loadgen measured {lg['chunks']} chunks, {lg['errors']} errors)")
assert acts is not None and acts >= lg["chunks"], f"Prometheus has {acts} Act requests, loadgen made {lg['chunks']}"
EOF
step "Prometheus scrapes the server"

compose down -v >/dev/null 2>&1
trap - EXIT
step "stack down"
echo "[compose-check] PASSED in $(($(date +%s) - start)) s (Grafana and the GPU service not run)"
