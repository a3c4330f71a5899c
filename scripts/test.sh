#!/usr/bin/env bash
# Builds everything and runs the whole test suite. This is the README's test command and what CI runs.
# Stages: the Release build and every ctest suite (build/ci); then the AddressSanitizer +
# UBSan build running the server and client unit/integration tests and the ThreadSanitizer build of
# the batcher/session-store tests (scripts/ci-sanitize.sh, build/asan, build/tsan); then the libFuzzer
# targets for a bounded time each (scripts/ci-fuzz.sh, build/fuzz).
#   STWAM_PARITY_DIR  parity fixtures (default ../shared/fixtures/parity; parity tests skip without them)
#   BUILD_DIR         build folder (default build/ci)
#   STAGES            stages to run (default "main sanitize fuzz"). Opt-in, with Docker (see
#                     deploy/README.md): docker (scripts/docker-smoke.sh: the CPU image built, run and
#                     checked), debian13 (scripts/docker-test.sh: the whole build and ctest suite on
#                     Debian 13 / LibTorch 2.6 in a container), compose (scripts/docker-compose-check.sh),
#                     e.g. STAGES="main docker".
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup-debian.sh
BUILD_DIR=${BUILD_DIR:-build/ci}
JOBS=${JOBS:-$(nproc)}
STAGES=${STAGES:-main sanitize fuzz}
# Paths relative to the checkout in ccache keys: the sanitizer trees (same depth as build/ci) then
# reuse the main build's LibTorch objects instead of compiling them again.
export CCACHE_BASEDIR=${CCACHE_BASEDIR:-$PWD}
export JOBS
start=$(date +%s)
status=0
for stage in $STAGES; do
  stage_start=$(date +%s)
  case $stage in
    main)
      cmake -S . -B "$BUILD_DIR" -G Ninja -DCMAKE_BUILD_TYPE=Release
      cmake --build "$BUILD_DIR" -j "$JOBS"
      echo "[test] build took $(( $(date +%s) - stage_start )) s"
      (cd "$BUILD_DIR" && ctest --output-on-failure -j "$JOBS" --timeout 900) || status=1
      ;;
    sanitize) bash scripts/ci-sanitize.sh || status=1 ;;
    fuzz) bash scripts/ci-fuzz.sh || status=1 ;;
    docker) BUILD_DIR="$BUILD_DIR" bash scripts/docker-smoke.sh || status=1 ;;
    debian13) STWAM_DEBIAN_RELEASE=13 bash scripts/docker-test.sh || status=1 ;;
    compose) BUILD_DIR="$BUILD_DIR" bash scripts/docker-compose-check.sh || status=1 ;;
    *) echo "[test] unknown stage '$stage' (main, sanitize, fuzz, docker, debian13, compose)" >&2; exit 2 ;;
  esac
  echo "[test] stage $stage took $(( $(date +%s) - stage_start )) s"
done
echo "[test] build + tests took $(( $(date +%s) - start )) s"
exit $status
