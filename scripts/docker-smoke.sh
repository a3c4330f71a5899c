#!/usr/bin/env bash
# Smoke test of the CPU image: builds docker/Dockerfile.cpu, runs the container with the
# bundled model and checks it from outside as a deployment would:
#   - stwam-health (host-built) waits for SERVING;
#   - the image's own stwam-loadgen runs two sessions against it with no error;
#   - a host-built stwam-sim runs a few open_drawer episodes (seeds the README's results use; the
#     bundled model succeeds in about 80% of them), losing no session and succeeding at least once;
#   - /metrics is scraped: the Act histogram counts exactly the simulator's queries;
#   - the server process runs as uid 10001;
#   - Docker's HEALTHCHECK (the image's own) reports healthy;
#   - `docker stop` drains the server, which exits 0.
# Prints the image size and each step's time. The base image is made with debootstrap only when no
# debian:12 exists and none can be pulled (scripts/docker-lib.sh).
#
# The container has no network of its own but its loopback (--network=none: no port clashes with
# the host); the host-built clients enter that network namespace with nsenter. Needs root and
# Debian's docker.io. Opt-in stage of scripts/test.sh: STAGES="main docker".
#
# Environment: BUILD_DIR (host build with stwam-health and stwam-sim, default build/ci; built when
# missing), STWAM_SMOKE_EPISODES (default 3), STWAM_IMAGE (default stwam-serve:cpu),
# STWAM_SMOKE_KEEP=1 keeps the stopped container.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
. scripts/docker-lib.sh

BUILD_DIR=${BUILD_DIR:-build/ci}
IMAGE=${STWAM_IMAGE:-stwam-serve:cpu}
EPISODES=${STWAM_SMOKE_EPISODES:-3}
OUT="$ROOT/build/docker/smoke"
NAME="stwam-smoke-$$"
mkdir -p "$OUT"

start=$(date +%s)
step_start=$start
timings=()
step() {
  local now
  now=$(date +%s)
  timings+=("$1: $((now - step_start)) s")
  echo "[docker-smoke] $1: $((now - step_start)) s"
  step_start=$now
}
fail() {
  echo "[docker-smoke] FAILED: $*" >&2
  if docker container inspect "$NAME" >/dev/null 2>&1; then
    docker logs --tail 40 "$NAME" >&2 || true
  fi
  exit 1
}
cleanup() {
  if [ "${STWAM_SMOKE_KEEP:-0}" != 1 ]; then docker rm -f "$NAME" >/dev/null 2>&1 || true; fi
}
trap cleanup EXIT

# ---- Host-built clients ------------------------------------------------------------------------------
HEALTH="$BUILD_DIR/server/stwam-health"
SIM="$BUILD_DIR/client/stwam-sim"
if [ ! -x "$HEALTH" ] || [ ! -x "$SIM" ]; then
  echo "[docker-smoke] building stwam-health and stwam-sim in $BUILD_DIR"
  cmake -S . -B "$BUILD_DIR" -G Ninja -DCMAKE_BUILD_TYPE=Release >/dev/null
  nice -n 10 cmake --build "$BUILD_DIR" --target stwam-health stwam-sim
fi
step "host clients"

# ---- Image ------------------------------------------------------------------------------------------------
docker_ensure_daemon "$ROOT/build/docker/dockerd.log"
docker_ensure_debian_image 12
step "base image debian:12"
docker build --cpu-shares=256 --network=host -f docker/Dockerfile.cpu -t "$IMAGE" . >"$OUT/build.log" 2>&1 \
  || { tail -40 "$OUT/build.log" >&2; fail "docker build (log: $OUT/build.log)"; }
grep -E '^runtime packages:' "$OUT/build.log" || true
step "docker build"
size=$(docker image inspect -f '{{.Size}}' "$IMAGE")
size_mb=$((size / 1000000))
echo "[docker-smoke] image $IMAGE: $size_mb MB"
# Size by package (bytes of the files each one really has in the image, after the runtime stage's
# exclusions), marked `base` when the base image already has it: build/docker/smoke/packages.tsv.
docker run --rm --network=none debian:12 dpkg-query -W -f='${Package}\n' >"$OUT/base-packages.txt"
docker run --rm --network=none --entrypoint bash "$IMAGE" -c '
  dpkg-query -W -f="\${Package}\n" | while read -r p; do
    bytes=$(dpkg -L "$p" | xargs -d "\n" stat -c "%s %F" 2>/dev/null | awk "\$2 == \"regular\" {s += \$1} END {print s + 0}")
    echo "$bytes $p"
  done
  echo "$(du -sb /opt/stwam | cut -f1) /opt/stwam"' \
  | sort -rn | awk 'NR == FNR {base[$1] = 1; next} {printf "%.1f\t%s\t%s\n", $1 / 1e6, $2, ($2 in base) ? "base" : ""}' \
    "$OUT/base-packages.txt" - >"$OUT/packages.tsv"
awk -F'\t' '{t += $1; if ($3 == "base") b += $1; else a += $1} END {
  printf "[docker-smoke] files by package: %.0f MB in all, %.0f MB in the base image'"'"'s packages, %.0f MB added\n", t, b, a}' \
  "$OUT/packages.tsv"
head -15 "$OUT/packages.tsv" | sed 's/^/[docker-smoke]   /'

# ---- Run ---------------------------------------------------------------------------------------------------
docker run -d --name "$NAME" --network=none --stop-timeout=45 "$IMAGE" >/dev/null
pid=$(docker inspect -f '{{.State.Pid}}' "$NAME")
[ "$pid" -gt 0 ] || fail "container did not start"
in_container_net() { nsenter -t "$pid" -n -- "$@"; }
in_container_net "$HEALTH" --target=127.0.0.1:50051 --wait_s=300 --timeout_ms=3000 \
  || fail "stwam-health: not SERVING within 300 s"
step "container start to SERVING"

# ---- Load from inside the image ------------------------------------------------------------------------
docker exec "$NAME" stwam-loadgen --sessions=2 --duration_s=3 --warmup_s=0 --json >"$OUT/loadgen.json" \
  || { cat "$OUT/loadgen.json" >&2; fail "the image's stwam-loadgen"; }
python3 - "$OUT/loadgen.json" <<'EOF'
import json, sys
j = json.load(open(sys.argv[1]))
print(f"[docker-smoke] stwam-loadgen: {j['sessions_created']} sessions, {j['chunks']} chunks, "
      f"Act p50 {j['latency_ms']['p50']:.0f} ms, p99 {j['latency_ms']['p99']:.0f} ms, {j['errors']} errors")
EOF
step "stwam-loadgen in the container"

# ---- Episodes -------------------------------------------------------------------------------------------
in_container_net "$SIM" --server=127.0.0.1:50051 --task=open_drawer --episodes="$EPISODES" --seed=100000 \
  --act_seed=777 --max_steps=250 --summary_json="$OUT/sim.json" --connect_timeout_s=60 >"$OUT/sim.log" 2>&1 \
  || { tail -20 "$OUT/sim.log" >&2; fail "stwam-sim"; }
tail -4 "$OUT/sim.log"
step "stwam-sim, $EPISODES episodes"

# ---- /metrics -------------------------------------------------------------------------------------------
in_container_net python3 - "$OUT/sim.json" "$EPISODES" "$OUT/loadgen.json" <<'EOF' || fail "/metrics"
import json, re, sys, urllib.request
summary = json.load(open(sys.argv[1]))
episodes = int(sys.argv[2])
loadgen = json.load(open(sys.argv[3]))
text = urllib.request.urlopen("http://127.0.0.1:9090/metrics", timeout=10).read().decode()
def value(name, **labels):
    total = 0.0
    for line in text.splitlines():
        m = re.match(r"^(\w+)(?:\{(.*)\})? (\S+)$", line)
        if not m or m.group(1) != name:
            continue
        have = dict(re.findall(r'(\w+)="([^"]*)"', m.group(2) or ""))
        if all(have.get(k) == v for k, v in labels.items()):
            total += float(m.group(3))
    return total
t = summary["totals"]
queries = t["queries"]
count = value("stwam_request_duration_seconds_count", rpc="Act", code="OK")
inf = value("stwam_request_duration_seconds_bucket", rpc="Act", code="OK", le="+Inf")
total_s = value("stwam_request_duration_seconds_sum", rpc="Act", code="OK")
not_found = value("stwam_requests_total", code="NOT_FOUND")
print(f"[docker-smoke] stwam-sim: {t['episodes']} episodes, {t['successes']} successes, {queries} queries, "
      f"{t['frames_pushed']} frames pushed; Act histogram: count {count:.0f} (= {queries} + {loadgen['chunks']} "
      f"of stwam-loadgen), +Inf bucket {inf:.0f}, "
      f"mean {1000 * total_s / max(count, 1):.1f} ms")
assert t["episodes"] == episodes, f"{t['episodes']} episodes, expected {episodes}"
assert queries > 0, "no Act call"
assert t.get("sessions_reopened", 0) == 0, "the session was lost and re-created"
assert loadgen["errors"] == 0, f"stwam-loadgen: {loadgen['error_kinds']}"
assert t["successes"] >= 1, f"the bundled model opened no drawer in {episodes} episodes"
# Every Act call so far: the simulator's queries and the load generator's chunks.
assert count == queries + loadgen["chunks"], \
    f"Act histogram counts {count}, the simulator made {queries} queries and stwam-loadgen {loadgen['chunks']}"
assert inf == count, f"+Inf bucket {inf} != count {count}"
assert total_s > 0, "Act durations sum to 0"
assert not_found == 0, f"{not_found} NOT_FOUND answers"
EOF
step "/metrics scrape"

# ---- uid ----------------------------------------------------------------------------------------------
uid=$(awk '/^Uid:/ {print $2}' "/proc/$pid/status")
[ "$uid" = 10001 ] || fail "stwam-server runs as uid $uid, not 10001"
echo "[docker-smoke] stwam-server (pid $pid on the host) runs as uid $uid"

# ---- HEALTHCHECK ----------------------------------------------------------------------------------------
health=""
for _ in $(seq 60); do
  health=$(docker inspect -f '{{.State.Health.Status}}' "$NAME")
  [ "$health" = healthy ] && break
  [ "$health" = unhealthy ] && break
  sleep 1
done
[ "$health" = healthy ] || fail "HEALTHCHECK status '$health'"
echo "[docker-smoke] HEALTHCHECK: $health"
step "uid + HEALTHCHECK"

# ---- Stop --------------------------------------------------------------------------------------------
docker stop "$NAME" >/dev/null
code=$(docker inspect -f '{{.State.ExitCode}}' "$NAME")
docker logs "$NAME" >"$OUT/server.log" 2>&1
[ "$code" = 0 ] || fail "exit code $code after docker stop"
grep -q "drained in" "$OUT/server.log" || fail "no drain in the server log ($OUT/server.log)"
echo "[docker-smoke] docker stop: $(grep -o 'drained in [0-9.]* s' "$OUT/server.log"), exit $code"
step "docker stop"

total=$(($(date +%s) - start))
{
  echo "image $IMAGE: $size_mb MB"
  printf '%s\n' "${timings[@]}"
  echo "total: $total s"
} >"$OUT/summary.txt"
echo "[docker-smoke] PASSED in $total s; image $size_mb MB (summary: $OUT/summary.txt)"
