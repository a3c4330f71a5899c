#!/usr/bin/env bash
# Builds everything and runs the whole test suite. This is the README's test command and what CI runs.
#   STWAM_PARITY_DIR  parity fixtures (default ../shared/fixtures/parity; parity tests skip without them)
#   BUILD_DIR         build folder (default build/ci)
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup-debian.sh
BUILD_DIR=${BUILD_DIR:-build/ci}
JOBS=${JOBS:-$(nproc)}
start=$(date +%s)
cmake -S . -B "$BUILD_DIR" -G Ninja -DCMAKE_BUILD_TYPE=Release
cmake --build "$BUILD_DIR" -j "$JOBS"
echo "[test] build took $(( $(date +%s) - start )) s"
cd "$BUILD_DIR"
ctest --output-on-failure -j "$JOBS" --timeout 900
echo "[test] build + tests took $(( $(date +%s) - start )) s"
