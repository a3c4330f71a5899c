#!/usr/bin/env bash
# Sanitizer stage of CI, run after the main build of scripts/test.sh:
#   asan  AddressSanitizer + UndefinedBehaviorSanitizer (+ LeakSanitizer): the server and client unit
#         and integration tests, which start the sanitized stwam-server, stwam-sim and stwam-piper.
#   tsan  ThreadSanitizer: the batcher, session store, frame history and shared cache tests.
# The LibTorch objects are left uninstrumented (cmake/sanitizers.cmake) and come from ccache when the
# main build ran with the same CCACHE_BASEDIR (the repository root) from a folder at the same depth
# (build/ci next to build/asan). Sanitizer reports of every process, child processes included, are
# written to <build>/sanitizer-logs; any report fails the stage.
#   STAGES          stages to run (default "asan tsan")
#   ASAN_BUILD_DIR  default build/asan;  TSAN_BUILD_DIR  default build/tsan
#   JOBS            parallel build jobs and tests (default nproc)
set -euo pipefail
cd "$(dirname "$0")/.."
STAGES=${STAGES:-asan tsan}
JOBS=${JOBS:-$(nproc)}
ASAN_BUILD_DIR=${ASAN_BUILD_DIR:-build/asan}
TSAN_BUILD_DIR=${TSAN_BUILD_DIR:-build/tsan}
export CCACHE_BASEDIR=${CCACHE_BASEDIR:-$PWD}
# Depend mode: a miss (every instrumented file) compiles once instead of preprocessing first, ~30%
# less CPU per miss (measured); hits from the main build are direct-mode hits either way.
export CCACHE_DEPEND=${CCACHE_DEPEND:-1}
# Inode cache: a hit hashes the ~3000 LibTorch headers once per run instead of once per file
# (measured 3.3 s -> 0.15 s CPU per hit).
export CCACHE_INODECACHE=${CCACHE_INODECACHE:-1}
TIMES_FILE=$(mktemp)
trap 'rm -f "$TIMES_FILE"' EXIT
failed=()

# timed <label> <command...>: runs the command in this shell and prints its wall time and the CPU
# time (user + sys) of everything it ran; returns the command's status.
timed() {
  local label=$1 status=0 t0 c0 c1
  shift
  t0=$(date +%s.%N)
  times >"$TIMES_FILE" && c0=$(awk 'NR == 2 {print $1, $2}' "$TIMES_FILE")
  "$@" || status=$?
  times >"$TIMES_FILE" && c1=$(awk 'NR == 2 {print $1, $2}' "$TIMES_FILE")
  awk -v label="$label" -v t0="$t0" -v t1="$(date +%s.%N)" -v c0="$c0" -v c1="$c1" '
    function sec(s, p) { split(s, p, /[ms]/); return p[1] * 60 + p[2] }
    BEGIN {
      split(c0, a, " "); split(c1, b, " ");
      u = sec(b[1]) - sec(a[1]); y = sec(b[2]) - sec(a[2]);
      printf "[sanitize] %s: %.0f s wall, %.0f s CPU (user %.0f + sys %.0f)\n", label, t1 - t0, u + y, u, y
    }'
  return $status
}

# configure <build dir> <STWAM_SANITIZE>: quiet unless it fails.
configure() {
  cmake -S . -B "$1" -G Ninja -DCMAKE_BUILD_TYPE=Release -DSTWAM_SANITIZE="$2" >"$1/configure.log" 2>&1 ||
    { cat "$1/configure.log"; return 1; }
}

# run_stage <name> <build dir> <STWAM_SANITIZE> <ctest label regex> <ctest exclude regex> <targets...>
run_stage() {
  local name=$1 dir=$2 sanitize=$3 labels=$4 exclude=$5
  shift 5
  local logs="$PWD/$dir/sanitizer-logs" stats="$PWD/$dir/ccache-stats.log"
  mkdir -p "$dir"
  rm -rf "$logs" "$stats"
  mkdir -p "$logs"
  echo "[sanitize] $name: configure + build of $*"
  if ! timed "$name configure" configure "$dir" "$sanitize" ||
     ! CCACHE_STATSLOG="$stats" timed "$name build" cmake --build "$dir" -j "$JOBS" --target "$@"; then
    failed+=("$name build")
    return 0
  fi
  if [ -s "$stats" ]; then
    CCACHE_STATSLOG="$stats" ccache --show-log-stats 2>/dev/null | grep -E "^ *(Hits|Misses):" |
      sed "s/^ */[sanitize] $name: ccache /" || true
  fi
  local status=0
  timed "$name tests" env -C "$dir" \
    ASAN_OPTIONS="${ASAN_OPTIONS:+$ASAN_OPTIONS:}log_path=$logs/asan" \
    UBSAN_OPTIONS="${UBSAN_OPTIONS:+$UBSAN_OPTIONS:}log_path=$logs/ubsan" \
    TSAN_OPTIONS="${TSAN_OPTIONS:+$TSAN_OPTIONS:}log_path=$logs/tsan" \
    ctest --output-on-failure -j "$JOBS" --timeout 900 -L "$labels" ${exclude:+-E "$exclude"} || status=$?
  if compgen -G "$logs/*" >/dev/null; then
    echo "[sanitize] $name: sanitizer reports (each fails the stage):"
    for f in "$logs"/*; do
      echo "----- $f"
      cat "$f"
    done
    status=1
  fi
  [ "$status" -eq 0 ] || failed+=("$name")
}

start=$(date +%s)
for stage in $STAGES; do
  case $stage in
    # Only the server and client test binaries are built here: the deploy checks, the soak and the
    # tests of stwam-bench (a model tool) run in the main stage.
    asan) run_stage asan "$ASAN_BUILD_DIR" address,undefined '^(unit|integration)$' '^(deploy|soak)\.|^tools\.stwam_bench' \
            stwam_server_tests stwam_client_tests ;;
    tsan) run_stage tsan "$TSAN_BUILD_DIR" thread '^concurrency$' '' stwam_concurrency_tests ;;
    *) echo "[sanitize] unknown stage '$stage' (asan, tsan)" >&2; exit 2 ;;
  esac
done
echo "[sanitize] all stages took $(( $(date +%s) - start )) s"
if [ ${#failed[@]} -ne 0 ]; then
  echo "[sanitize] FAILED: ${failed[*]}" >&2
  exit 1
fi
