#!/usr/bin/env bash
# The Debian 13 lane: builds the whole project against that release's LibTorch (2.6; 1.13 on
# Debian 12) in a container of docker/Dockerfile.cpu's `deps` stage and runs the full ctest suite there.
# The checkout is mounted read-only; the build folder and ccache live in Docker volumes, so a second
# run rebuilds only what changed. The tests run with no network but the container's own loopback.
#
#   scripts/docker-test.sh        (or STAGES=debian13 scripts/test.sh)
#
# Environment: STWAM_DEBIAN_RELEASE (default 13), JOBS (default nproc), STWAM_PARITY_DIR (default
# ../shared/fixtures/parity, mounted read-only when present).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
. scripts/docker-lib.sh

RELEASE=${STWAM_DEBIAN_RELEASE:-13}
JOBS=${JOBS:-$(nproc)}
DEPS_IMAGE="stwam-serve:deps-debian$RELEASE"
VOLUME_PREFIX="stwam-debian$RELEASE"
PARITY_DIR=${STWAM_PARITY_DIR:-$ROOT/../shared/fixtures/parity}

start=$(date +%s)
step_start=$start
step() {
  local now
  now=$(date +%s)
  echo "[docker-test] $1: $((now - step_start)) s"
  step_start=$now
}

docker_ensure_daemon "$ROOT/build/docker/dockerd.log"
docker_ensure_debian_image "$RELEASE"
step "base image debian:$RELEASE"

docker build --cpu-shares=256 --network=host -f docker/Dockerfile.cpu --target deps \
  --build-arg "DEBIAN_IMAGE=debian:$RELEASE" -t "$DEPS_IMAGE" .
step "image $DEPS_IMAGE (scripts/setup-debian.sh)"

mounts=(-v "$ROOT:/src:ro" -v "$VOLUME_PREFIX-build:/build" -v "$VOLUME_PREFIX-ccache:/root/.ccache")
if [ -d "$PARITY_DIR" ]; then
  mounts+=(-v "$(cd "$PARITY_DIR" && pwd):/parity:ro")
fi
rc=0
docker run --rm --cpu-shares=256 --network=none "${mounts[@]}" -e JOBS="$JOBS" -e CCACHE_BASEDIR=/src \
  -e STWAM_PARITY_DIR=/parity "$DEPS_IMAGE" bash -c '
    set -euo pipefail
    echo "[docker-test] $(. /etc/os-release && echo "$PRETTY_NAME"), LibTorch $(dpkg-query -W -f="\${Version}" libtorch-dev)"
    t0=$(date +%s)
    cmake -S /src -B /build/ci -G Ninja -DCMAKE_BUILD_TYPE=Release >/build/cmake.log
    nice -n 10 cmake --build /build/ci -j "$JOBS"
    echo "[docker-test] build: $(( $(date +%s) - t0 )) s"
    t1=$(date +%s)
    cd /build/ci
    rc=0
    ctest --output-on-failure -j "$JOBS" --timeout 900 || rc=$?
    echo "[docker-test] ctest: $(( $(date +%s) - t1 )) s"
    exit $rc' || rc=$?
step "build + ctest in the container"
echo "[docker-test] total: $(($(date +%s) - start)) s, exit $rc"
exit $rc
