#!/usr/bin/env bash
# CI fuzzing: builds the libFuzzer targets of tests/fuzz with the release's clang (14 on Debian 12, 19 on 13; coverage + ASan + UBSan)
# in build/fuzz, compiling only what they need (no model library, no clients, no GoogleTest suites), and
# runs each for a bounded time over its checked-in seeds and regressions (`ctest -L fuzz`). Fails on any
# finding; the input that caused it is left in build/fuzz/fuzz-artifacts/<target>/.
#
#   scripts/ci-fuzz.sh [--build-only]
#
# Environment: STWAM_FUZZ_BUILD_DIR (default build/fuzz), STWAM_FUZZ_CI_SECONDS (seconds per target,
# default 20), JOBS (parallel compile jobs and fuzzers, default 2).
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
BUILD="${STWAM_FUZZ_BUILD_DIR:-$ROOT/build/fuzz}"
SECONDS_PER_TARGET="${STWAM_FUZZ_CI_SECONDS:-20}"
JOBS="${JOBS:-2}"
TARGETS=(safetensors_fuzz checkpoint_fuzz observation_fuzz policy_service_fuzz piper_protocol_fuzz)

# The clang that scripts/setup-debian.sh installs for this release; STWAM_FUZZ_CLANG_VERSION overrides it.
. /etc/os-release
case "${VERSION_ID:-}" in
  13) default_clang=19 ;;
  *) default_clang=14 ;;
esac
CLANG_VERSION="${STWAM_FUZZ_CLANG_VERSION:-$default_clang}"
for tool in "clang-$CLANG_VERSION" "clang++-$CLANG_VERSION"; do
  if ! command -v "$tool" >/dev/null 2>&1; then
    echo "[ci-fuzz] $tool not found: run scripts/setup-debian.sh (clang-$CLANG_VERSION, libclang-rt-$CLANG_VERSION-dev)" >&2
    exit 1
  fi
done

start=$(date +%s)
echo "[ci-fuzz] configure $BUILD"
CC="clang-$CLANG_VERSION" CXX="clang++-$CLANG_VERSION" cmake -S "$ROOT" -B "$BUILD" -G Ninja -DCMAKE_BUILD_TYPE=Release -DCMAKE_CXX_FLAGS_RELEASE="-O2 -DNDEBUG" \
  -DSTWAM_BUILD_FUZZERS=ON -DSTWAM_BUILD_MODEL=OFF -DSTWAM_BUILD_CLIENTS=OFF -DSTWAM_BUILD_TESTS=OFF \
  -DSTWAM_FUZZ_CI_SECONDS="$SECONDS_PER_TARGET" >/dev/null
echo "[ci-fuzz] build ${TARGETS[*]}"
ninja -C "$BUILD" -j "$JOBS" "${TARGETS[@]}"
built=$(date +%s)
echo "[ci-fuzz] built in $((built - start)) s"
if [ "${1:-}" = "--build-only" ]; then exit 0; fi

echo "[ci-fuzz] run each fuzzer for ${SECONDS_PER_TARGET} s (ctest -L fuzz)"
rc=0
(cd "$BUILD" && ctest -L fuzz -j "$JOBS" --output-on-failure) || rc=$?
echo "[ci-fuzz] done in $(($(date +%s) - start)) s (build $((built - start)) s)"
exit $rc
