#!/usr/bin/env bash
# The GPU check: builds the model part against the machine's own PyTorch, runs the device parity
# tests and times stwam-bench and the official Python code at the same configuration, in one run,
# writing everything as JSON. Made for a machine without network that receives a copy of the working
# tree and the ignored folder .gpu-deps/ (which --stage_deps fills here, on a Debian 12 machine).
#
#   bash scripts/gpu-check.sh --stage_deps --official=/tmp/stwam-official --official_commit=df335b0  # fills .gpu-deps/
#   bash scripts/gpu-check.sh --device=cuda --preset=paper-libero --official=.gpu-deps/official --out=$OUT
#   bash scripts/gpu-check.sh --device=cpu --preset=demo --batches=1,2       # the same run on a CPU
#
# Flags: --device=cuda|cpu (cuda), --preset=NAME (paper-libero), --official=DIR (the official
# checkout; default .gpu-deps/official), --out=DIR (out/gpu-check), --batches=LIST (1,4,8,16),
# --dtype=bf16|fp32 (bf16, the timing runs; the parity tests run both), --iters=N (20) and
# --warmup=N (3) (the official benchmark_action_chunk_latency.py protocol: perf_counter around each
# call, CUDA-synchronised), --jobs=N (every core), --build_dir=DIR (build/gpu), --skip=STEP,... (steps
# not to run, e.g. --skip=parity,cxx_nocair for a rerun that keeps the earlier build), --stage_deps
# (with --official=DIR and, for a checkout without .git, --official_commit=SHA, recorded in the JSON).
# Environment: PYTHON (the interpreter with torch; default python3, else /usr/bin/python3),
# STWAM_PARITY_DIR (default .gpu-deps/parity, else ../shared/fixtures/parity), TORCH_CUDA_ARCH_LIST
# (default: the GPU's compute capability).
#
# Steps (each one's exit status, time and log are recorded in steps.jsonl; a failed step does not stop
# the run, the steps after it run with what there is):
#   env       env.json: nvidia-smi, torch (version, CUDA, C++ ABI), every build prerequisite of the
#             model-only build, found or not and what stands in for it (also on stderr)
#   prefix    unpacks .gpu-deps/prefix.tar.xz when nlohmann-json, PCRE2, ICU or pkg-config is missing
#   gtest     builds googletest with torch's C++ ABI unless the system one fits
#   configure the `model-only` preset into --build_dir, tests on, against torch.utils.cmake_prefix_path
#   build     stwam-bench, then stwam_device_tests (ParityDevice.*), with every core
#   parity    ParityDevice.* with STWAM_TEST_DEVICE=--device: float32 (TF32 off) and bfloat16
#             against the official actions -> parity_device.json (gtest JSON, bf16 errors included)
#   config    the preset's config.json (stwam-bench --print_config; .gpu-deps/configs/ without a build)
#   cxx       stwam-bench at every batch size on one model -> cxx.json (per-stage medians: vae, dino,
#             vlm, cair, prefill, denoise, total); when the official side cannot build CAIR (no
#             transformers with Qwen3-VL), also the preset without CAIR -> cxx_nocair.json
#   official  scripts/bench-official.py --no_export at the same config, device, dtype, batches and
#             protocol, random weights -> official/ (batch 1 = the official infer_action, which takes
#             batch 1 only; N > 1 = the official methods on N queries at once, mode "batched")
#   summary   summary.json: the table with official / C++ ratios (like with like: without CAIR on
#             the official side, against the C++ run without it), ParityDevice, failed steps; printed
# Exit status: 0 when every step succeeded, 1 otherwise (summary.json is written either way).
set -uo pipefail
cd "$(dirname "$0")/.." || exit 2
ROOT=$PWD

DEVICE=cuda PRESET=paper-libero OFFICIAL="" OUT=out/gpu-check BATCHES=1,4,8,16 DTYPE=bf16 ITERS=20 WARMUP=3
JOBS=$(nproc) BUILD_DIR=build/gpu DEPS=$ROOT/.gpu-deps STAGE_DEPS=0 GTEST_FROM_SOURCE=0 SKIP="" OFFICIAL_COMMIT=""
for arg in "$@"; do
  case $arg in
    --device=*) DEVICE=${arg#*=} ;;
    --preset=*) PRESET=${arg#*=} ;;
    --official=*) OFFICIAL=${arg#*=} ;;
    --out=*) OUT=${arg#*=} ;;
    --batches=*) BATCHES=${arg#*=} ;;
    --dtype=*) DTYPE=${arg#*=} ;;
    --iters=*) ITERS=${arg#*=} ;;
    --warmup=*) WARMUP=${arg#*=} ;;
    --jobs=*) JOBS=${arg#*=} ;;
    --build_dir=*) BUILD_DIR=${arg#*=} ;;
    --skip=*) SKIP=,${arg#*=}, ;;
    --stage_deps) STAGE_DEPS=1 ;;
    --official_commit=*) OFFICIAL_COMMIT=${arg#*=} ;;
    --gtest_from_source) GTEST_FROM_SOURCE=1 ;;  # Exercises the old-ABI path on a machine that does not need it.
    -h|--help) sed -n '2,/^set -uo/p' "$0" | sed '$d; s/^# \{0,1\}//'; exit 0 ;;
    *) echo "gpu-check: unknown argument $arg (--help)" >&2; exit 2 ;;
  esac
done
[[ $BATCHES =~ ^[0-9]+(,[0-9]+)*$ ]] || { echo "gpu-check: --batches=$BATCHES is not a comma list" >&2; exit 2; }

# The interpreter with torch: $PYTHON, else python3, else the Debian one.
PY=${PYTHON:-python3}
if [[ -z ${PYTHON:-} ]] && ! python3 -c 'import torch' >/dev/null 2>&1 && /usr/bin/python3 -c 'import torch' >/dev/null 2>&1
then
  PY=/usr/bin/python3
fi
HELPER=(/usr/bin/env "$PY" "$ROOT/scripts/gpu_check.py")
log() { echo "[gpu-check] $*" >&2; }

if [[ $STAGE_DEPS == 1 ]]; then
  [[ -n $OFFICIAL ]] || { echo "gpu-check: --stage_deps needs --official=DIR (the official checkout)" >&2; exit 2; }
  bench=""
  for b in "$BUILD_DIR/model/stwam-bench" build/ci/model/stwam-bench build/release/model/stwam-bench; do
    [[ -x $b ]] && { bench=$b; break; }
  done
  exec "${HELPER[@]}" stage --official="$OFFICIAL" --deps="$DEPS" --stwam_bench="$bench" \
    ${OFFICIAL_COMMIT:+--official_commit="$OFFICIAL_COMMIT"} --parity="${STWAM_PARITY_DIR:-$ROOT/../shared/fixtures/parity}"
fi
[[ -n $OFFICIAL ]] || OFFICIAL=$DEPS/official

mkdir -p "$OUT/logs"
OUT=$(cd "$OUT" && pwd)
: >"$OUT/steps.jsonl"
printf '{"device": "%s", "preset": "%s", "dtype": "%s", "batches": [%s], "iters": %s, "warmup": %s,\n "jobs": %s, "official": "%s", "build_dir": "%s"}\n' \
  "$DEVICE" "$PRESET" "$DTYPE" "$BATCHES" "$ITERS" "$WARMUP" "$JOBS" "$OFFICIAL" "$BUILD_DIR" >"$OUT/run.json"
FAILED=0

# step NAME TIMEOUT_S QUIET CMD...: runs CMD with its output in logs/NAME.log (and on the terminal
# unless QUIET=1), records {step, rc, seconds, log} in steps.jsonl; 124 = it ran past TIMEOUT_S.
step() {
  local name=$1 limit=$2 quiet=$3 rc t0
  shift 3
  if [[ $SKIP == *",$name,"* ]]; then
    printf '{"step": "%s", "rc": 0, "seconds": 0, "log": null, "skipped": "--skip"}\n' "$name" >>"$OUT/steps.jsonl"
    log "$name: skipped (--skip)"
    return 0
  fi
  log "$name: $*"
  # timeout runs programs; a function of this script runs in a bash that has its definition.
  if declare -F "$1" >/dev/null; then set -- bash -c "$(declare -f "$1"); $1 \"\$@\"" "$1" "${@:2}"; fi
  t0=$(date +%s.%N)
  if [[ $quiet == 1 ]]; then
    timeout --kill-after=10 "$limit" "$@" >"$OUT/logs/$name.log" 2>&1
    rc=$?
  else
    timeout --kill-after=10 "$limit" "$@" 2>&1 | tee "$OUT/logs/$name.log"
    rc=${PIPESTATUS[0]}
  fi
  local secs
  secs=$(awk -v a="$t0" -v b="$(date +%s.%N)" 'BEGIN { printf "%.1f", b - a }')
  printf '{"step": "%s", "rc": %d, "seconds": %s, "log": "logs/%s.log"}\n' "$name" "$rc" "$secs" "$name" \
    >>"$OUT/steps.jsonl"
  if [[ $rc != 0 ]]; then
    FAILED=1
    log "$name FAILED (rc $rc, ${secs} s); the end of logs/$name.log:"
    tail -n 15 "$OUT/logs/$name.log" | sed 's/^/    /' >&2
  else
    log "$name done in ${secs} s"
  fi
  return "$rc"
}
# skip NAME WHY: records a step that could not run.
skip() {
  printf '{"step": "%s", "rc": -1, "seconds": 0, "log": null, "skipped": "%s"}\n' "$1" "$2" >>"$OUT/steps.jsonl"
  FAILED=1
  log "$1 SKIPPED: $2"
}

# ---- env -------------------------------------------------------------------------------------------------
step env 300 0 "${HELPER[@]}" env --out="$OUT" --deps="$DEPS" --torch_python="$PY" --device="$DEVICE"
TORCH_OK=0 TORCH_PREFIX="" TORCH_CXX11_ABI=1 HAVE_NINJA=0 NEED_PREFIX=0 HAVE_PKG_CONFIG=1 NVCC="" SYSTEM_GTEST=0
OFFICIAL_CAIR=0 CUDA_ARCH=""
# shellcheck disable=SC1091
[[ -f $OUT/env.sh ]] && source "$OUT/env.sh"
command -v nvidia-smi >/dev/null && nvidia-smi -L 2>/dev/null | sed 's/^/[gpu-check] /' >&2

# ---- prefix, gtest ---------------------------------------------------------------------------------------
PREFIX=$ROOT/$BUILD_DIR-deps/prefix
PREFIX_PATHS=()
[[ -d $TORCH_PREFIX ]] && PREFIX_PATHS+=("$TORCH_PREFIX")
CMAKE_EXTRA=()
if [[ $NEED_PREFIX == 1 || ($SYSTEM_GTEST == 0 && ! -d /usr/src/googletest) ]]; then
  if [[ -f $DEPS/prefix.tar.xz ]]; then
    step prefix 300 1 "${HELPER[@]}" unpack --deps="$DEPS" --into="$PREFIX"
  else
    skip prefix "prerequisites are missing and $DEPS/prefix.tar.xz is not there (run --stage_deps on Debian 12)"
  fi
fi
if [[ $NEED_PREFIX == 1 && -d $PREFIX ]]; then
  PREFIX_PATHS+=("$PREFIX")
  export PKG_CONFIG_PATH=$PREFIX/lib/pkgconfig${PKG_CONFIG_PATH:+:$PKG_CONFIG_PATH}
  export LD_LIBRARY_PATH=$PREFIX/lib${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}
  [[ $HAVE_PKG_CONFIG == 1 ]] || CMAKE_EXTRA+=("-DPKG_CONFIG_EXECUTABLE=$PREFIX/bin/pkg-config")
fi
GENERATOR=()
[[ $HAVE_NINJA == 1 ]] || GENERATOR=(-G "Unix Makefiles")
if [[ $SYSTEM_GTEST == 0 || $GTEST_FROM_SOURCE == 1 ]]; then
  GTEST_SRC=/usr/src/googletest
  [[ -d $GTEST_SRC ]] || GTEST_SRC=$PREFIX/src/googletest
  GTEST_BUILD=$ROOT/$BUILD_DIR-deps/googletest
  if [[ -d $GTEST_SRC ]]; then
    # shellcheck disable=SC2317  # (run through step)
    build_gtest() {  # build_gtest SRC BUILD JOBS ABI [GENERATOR ARGS...]
      cmake -S "$1" -B "$2" "${@:5}" -DCMAKE_BUILD_TYPE=Release -DBUILD_GMOCK=OFF -DCMAKE_POSITION_INDEPENDENT_CODE=ON \
        -DCMAKE_INSTALL_PREFIX="$2/install" -DCMAKE_CXX_FLAGS="-D_GLIBCXX_USE_CXX11_ABI=$4" &&
        cmake --build "$2" -j "$3" && cmake --install "$2"
    }
    if step gtest 600 1 build_gtest "$GTEST_SRC" "$GTEST_BUILD" "$JOBS" "$TORCH_CXX11_ABI" "${GENERATOR[@]}"; then
      PREFIX_PATHS=("$GTEST_BUILD/install" "${PREFIX_PATHS[@]}")
      CMAKE_EXTRA+=("-DGTest_DIR=$(dirname "$(find "$GTEST_BUILD/install" -name GTestConfig.cmake | head -n 1)")")
    fi
  else
    skip gtest "no googletest sources (/usr/src/googletest or the staged prefix)"
  fi
fi
# A CUDA torch's CMake config needs the toolkit (CUDAToolkit_ROOT; CUDA_TOOLKIT_ROOT_DIR for older torch)
# and otherwise probes the GPU's architecture by compiling with nvcc; the env step read it from torch.
if [[ -n $NVCC ]]; then
  CUDA_ROOT=$(dirname "$(dirname "$NVCC")")
  CMAKE_EXTRA+=("-DCUDAToolkit_ROOT=$CUDA_ROOT" "-DCUDA_TOOLKIT_ROOT_DIR=$CUDA_ROOT" "-DCMAKE_CUDA_COMPILER=$NVCC")
fi
[[ -n ${CUDA_ARCH:-} ]] && export TORCH_CUDA_ARCH_LIST=${TORCH_CUDA_ARCH_LIST:-$CUDA_ARCH}

# ---- configure, build ------------------------------------------------------------------------------------
BENCH=$ROOT/$BUILD_DIR/model/stwam-bench
DEVICE_TESTS=$ROOT/$BUILD_DIR/tests/stwam_device_tests
PREFIX_LIST=$(IFS=';'; echo "${PREFIX_PATHS[*]}")
if step configure 300 1 cmake --preset model-only -B "$BUILD_DIR" "${GENERATOR[@]}" -DSTWAM_BUILD_TESTS=ON \
  -DCMAKE_PREFIX_PATH="$PREFIX_LIST" "${CMAKE_EXTRA[@]}"; then
  step build_bench 1200 1 cmake --build "$BUILD_DIR" -j "$JOBS" --target stwam-bench
  step build_tests 900 1 cmake --build "$BUILD_DIR" -j "$JOBS" --target stwam_device_tests
else
  skip build_bench "configure failed"
  skip build_tests "configure failed"
fi

# ---- parity ----------------------------------------------------------------------------------------------
PARITY=${STWAM_PARITY_DIR:-}
[[ -n $PARITY && -d $PARITY ]] || PARITY=$DEPS/parity
[[ -d $PARITY ]] || PARITY=$ROOT/../shared/fixtures/parity
if [[ -x $DEVICE_TESTS ]]; then
  step parity 600 0 env STWAM_TEST_DEVICE="$DEVICE" STWAM_PARITY_DIR="$PARITY" "$DEVICE_TESTS" \
    --gtest_filter='ParityDevice.*' --gtest_output="json:$OUT/parity_device.json"
else
  skip parity "stwam_device_tests was not built"
fi

# ---- config, cxx -----------------------------------------------------------------------------------------
CONFIG=$OUT/config.json
# shellcheck disable=SC2317  # (run through step)
to_file() {  # to_file FILE CMD...: CMD's stdout in FILE, only when CMD succeeds.
  "${@:2}" >"$1.tmp" && mv "$1.tmp" "$1"
}
if [[ -x $BENCH ]]; then
  step config 60 1 to_file "$CONFIG" "$BENCH" --preset="$PRESET" --print_config
elif [[ -f $DEPS/configs/$PRESET.json ]]; then
  cp "$DEPS/configs/$PRESET.json" "$CONFIG"
  log "config: stwam-bench was not built; using the staged $DEPS/configs/$PRESET.json"
else
  skip config "no stwam-bench and no staged configs/$PRESET.json"
fi
CAIR=0
CAIR_OF='import json, sys; print(int(json.load(open(sys.argv[1]))["cair"]["enabled"]))'
[[ -f $CONFIG ]] && CAIR=$("$PY" -c "$CAIR_OF" "$CONFIG")
NOCAIR=0
[[ $CAIR == 1 && $OFFICIAL_CAIR == 0 ]] && NOCAIR=1
BENCH_FLAGS=(--device="$DEVICE" --dtype="$DTYPE" --batch="$BATCHES" --iters="$ITERS" --warmup="$WARMUP" --json)
if [[ -x $BENCH ]]; then
  step cxx 1200 1 to_file "$OUT/cxx.json" "$BENCH" --preset="$PRESET" "${BENCH_FLAGS[@]}"
  if [[ $NOCAIR == 1 ]]; then
    "${HELPER[@]}" nocair "$CONFIG" "$OUT/config_nocair.json"
    step cxx_nocair 1200 1 to_file "$OUT/cxx_nocair.json" "$BENCH" --config="$OUT/config_nocair.json" \
      "${BENCH_FLAGS[@]}"
  fi
else
  skip cxx "stwam-bench was not built"
fi

# ---- official --------------------------------------------------------------------------------------------
if [[ -f $OFFICIAL/src/fastwam/models/wan22/fastwam_vae_dino_mot.py && -f $CONFIG && $TORCH_OK == 1 ]]; then
  COMMIT=()
  [[ -f $OFFICIAL/COMMIT ]] && COMMIT=(--official_commit="$(cat "$OFFICIAL/COMMIT")")
  NO_CAIR=()
  [[ $NOCAIR == 1 ]] && NO_CAIR=(--no_cair)
  step official 1800 0 "$PY" scripts/bench-official.py --official_dir="$OFFICIAL" "${COMMIT[@]}" --out="$OUT/official" \
    --config="$CONFIG" "${NO_CAIR[@]}" --device="$DEVICE" --dtype="$DTYPE" --batch="$BATCHES" --iters="$ITERS" \
    --warmup="$WARMUP" --threads="$JOBS" --blas_threads=0
else
  skip official "needs the official code ($OFFICIAL), the config and torch (TORCH_OK=$TORCH_OK)"
fi

# ---- summary ---------------------------------------------------------------------------------------------
"${HELPER[@]}" summary --out="$OUT" || FAILED=1
exit "$FAILED"
