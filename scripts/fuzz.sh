#!/usr/bin/env bash
# Longer fuzzing runs:
#
#   scripts/fuzz.sh [seconds] [target...]
#
# seconds: per target (default 600). Targets: safetensors checkpoint observation policy_service
# piper_protocol (default: all, one after the other). Builds them first (scripts/ci-fuzz.sh --build-only).
# Each target starts from its checked-in seeds and regressions plus what earlier runs found, and writes
# to a work dir (default build/fuzz/work, or $STWAM_FUZZ_WORK):
#   <work>/<target>/corpus/    new inputs (kept between runs; copy interesting ones to tests/fuzz/corpus)
#   <work>/<target>/findings/  crash-*, timeout-*, oom-*, leak-* inputs
#   <work>/<target>/log.txt    the libFuzzer log
# and prints a summary: executions, exec/s, coverage (edges, features), corpus size, findings per target.
# By default a target stops at its first finding; STWAM_FUZZ_KEEP_GOING=1 runs it in libFuzzer's fork
# mode, which records the finding and goes on. Exit status: 1 if anything was found.
set -uo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
BUILD="${STWAM_FUZZ_BUILD_DIR:-$ROOT/build/fuzz}"
WORK="${STWAM_FUZZ_WORK:-$BUILD/work}"
SECONDS_PER_TARGET=600
if [ $# -gt 0 ] && [[ "$1" =~ ^[0-9]+$ ]]; then
  SECONDS_PER_TARGET=$1
  shift
fi
ALL=(safetensors checkpoint observation policy_service piper_protocol)
TARGETS=("$@")
[ ${#TARGETS[@]} -eq 0 ] && TARGETS=("${ALL[@]}")
for t in "${TARGETS[@]}"; do
  [[ " ${ALL[*]} " == *" $t "* ]] || { echo "[fuzz] unknown target '$t' (targets: ${ALL[*]})" >&2; exit 2; }
done

"$ROOT/scripts/ci-fuzz.sh" --build-only || exit 2

export ASAN_OPTIONS="${ASAN_OPTIONS:-detect_leaks=1}"
export LSAN_OPTIONS="${LSAN_OPTIONS:-suppressions=$ROOT/tests/fuzz/lsan.supp:print_suppressions=0}"
export UBSAN_OPTIONS="${UBSAN_OPTIONS:-print_stacktrace=1:halt_on_error=1}"
summary=()
found_any=0
for t in "${TARGETS[@]}"; do
  env_file="$BUILD/fuzz-targets/$t.env"
  [ -f "$env_file" ] || { echo "[fuzz] $env_file missing (target not configured?)" >&2; exit 2; }
  FUZZER="" SEEDS="" REGRESSIONS="" FLAGS=""
  # shellcheck disable=SC1090
  source "$env_file"
  dir="$WORK/$t"
  mkdir -p "$dir/corpus" "$dir/findings"
  dirs=("$dir/corpus" "$SEEDS")
  [ -d "$REGRESSIONS" ] && dirs+=("$REGRESSIONS")
  mode=()
  if [ -n "${STWAM_FUZZ_KEEP_GOING:-}" ]; then
    mode=(-fork=1 -ignore_crashes=1 -ignore_timeouts=1 -ignore_ooms=1)
  fi
  touch "$dir/.start"
  before=$(find "$dir/findings" -type f | wc -l)
  echo "[fuzz] $t: ${SECONDS_PER_TARGET} s, log $dir/log.txt"
  # shellcheck disable=SC2086
  "$FUZZER" -max_total_time="$SECONDS_PER_TARGET" -timeout=10 -rss_limit_mb=2048 -print_final_stats=1 \
    -artifact_prefix="$dir/findings/" $FLAGS "${mode[@]}" "${dirs[@]}" >"$dir/log.txt" 2>&1
  rc=$?
  after=$(find "$dir/findings" -type f | wc -l)
  new=$((after - before))
  execs=$(grep -o 'stat::number_of_executed_units: *[0-9]*' "$dir/log.txt" | grep -o '[0-9]*$' | tail -1)
  rate=$(grep -o 'stat::average_exec_per_sec: *[0-9]*' "$dir/log.txt" | grep -o '[0-9]*$' | tail -1)
  last=$(grep -E '^#[0-9]+.*cov: ' "$dir/log.txt" | tail -1)
  if [ -z "$execs" ]; then  # Fork mode has no final stats: take the last status line.
    execs=$(sed -E 's/^#([0-9]+).*/\1/' <<<"$last")
    rate=$(grep -oE 'exec/s: [0-9]+' <<<"$last" | grep -oE '[0-9]+')
  fi
  cov=$(grep -oE 'cov: [0-9]+' <<<"$last" | grep -oE '[0-9]+')
  ft=$(grep -oE 'ft: [0-9]+' <<<"$last" | grep -oE '[0-9]+')
  corp=$(find "$dir/corpus" -type f | wc -l)
  status="ok"
  if [ "$new" -gt 0 ] || { [ $rc -ne 0 ] && [ -z "${STWAM_FUZZ_KEEP_GOING:-}" ]; }; then
    status="FOUND $new: $(find "$dir/findings" -type f -newer "$dir/.start" -printf '%f ' | head -c 300)"
    found_any=1
  fi
  summary+=("$(printf '%-15s execs %-10s exec/s %-6s cov %-6s ft %-6s corpus %-6s %s' "$t" "${execs:-?}" \
    "${rate:-?}" "${cov:-?}" "${ft:-?}" "$corp" "$status")")
done

echo
echo "[fuzz] summary (${SECONDS_PER_TARGET} s per target; work dir $WORK)"
for line in "${summary[@]}"; do echo "  $line"; done
exit $found_any
