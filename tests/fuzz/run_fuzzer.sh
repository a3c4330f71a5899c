#!/usr/bin/env bash
# ctest driver for one libFuzzer target (tests/fuzz/CMakeLists.txt):
#   run_fuzzer.sh <fuzzer> <seconds> <artifact dir> <corpus dir>... [-- <extra libFuzzer flags>]
# Replays every regression input (regressions/<name>/), runs every input of the corpus dirs (read,
# never written), then fuzzes for <seconds>; new inputs go to a temporary directory that is removed
# afterwards. Exits non-zero on any finding (crash, sanitizer report, timeout > 10 s, RSS > 2 GB,
# leak); the input that caused it is kept in <artifact dir>.
set -uo pipefail

fuzzer=$1 seconds=$2 artifacts=$3
shift 3
dirs=()
while [ $# -gt 0 ] && [ "$1" != "--" ]; do
  [ -d "$1" ] && dirs+=("$1")  # regressions/<name> exists only once something was found.
  shift
done
[ $# -gt 0 ] && shift
extra=("$@")

work=$(mktemp -d "${TMPDIR:-/tmp}/stwam-fuzz.XXXXXX")
trap 'rm -rf "$work"' EXIT
mkdir -p "$artifacts"

# -timeout/-rss_limit_mb: a hang or a 2 GB allocation is a finding; UBSan and ASan stop at the first
# report.
export ASAN_OPTIONS="${ASAN_OPTIONS:-detect_leaks=1}"
export LSAN_OPTIONS="${LSAN_OPTIONS:-suppressions=$(dirname "$0")/lsan.supp:print_suppressions=0}"
export UBSAN_OPTIONS="${UBSAN_OPTIONS:-print_stacktrace=1:halt_on_error=1}"
# Regressions first, each whole: libFuzzer cuts corpus files (and, with -max_len, named files) to
# -max_len, and some regression inputs are larger than that.
regressions=() replay_flags=()
for d in "${dirs[@]}"; do
  if [[ "$d" == */regressions/* ]]; then
    while IFS= read -r -d '' f; do regressions+=("$f"); done < <(find "$d" -type f -print0)
  fi
done
for f in "${extra[@]}"; do [[ "$f" == -max_len=* ]] || replay_flags+=("$f"); done
if [ ${#regressions[@]} -gt 0 ]; then
  if ! "$fuzzer" -timeout=10 -rss_limit_mb=2048 "${replay_flags[@]}" "${regressions[@]}"; then
    echo "run_fuzzer.sh: $(basename "$fuzzer") fails on a checked-in regression input (above)" >&2
    exit 1
  fi
fi

"$fuzzer" -max_total_time="$seconds" -timeout=10 -rss_limit_mb=2048 -print_final_stats=1 \
  -artifact_prefix="$artifacts/" "${extra[@]}" "$work" "${dirs[@]}"
rc=$?
if [ $rc -ne 0 ]; then
  echo "run_fuzzer.sh: $(basename "$fuzzer") failed (exit $rc); the input is in $artifacts:" >&2
  ls -l "$artifacts" >&2
fi
exit $rc
