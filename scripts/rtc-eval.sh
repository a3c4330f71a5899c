#!/usr/bin/env bash
# Closed-loop comparison of chunk execution under inference delay (issue: real-time chunking):
# synchronous, async latest, temporal-ensemble average, guided RTC and training-time RTC, at each
# injected delay, on one task. Writes OUT/rtc.md (success, boundary/within jerk, stood-still time per
# cell), OUT/rtc.json and, with python3-pil, OUT/rtc.png.
#   MODEL_DIR      model for the first four columns (default models/default)
#   RTC_MODEL_DIR  model trained with stwam-train --rtc_max_delay for the training-time column
#                  (default out/rtc-trained; the column is skipped when it has no config.json)
#   TASK           simulator task (default open_drawer: the one the bundled model solved when docs/rtc.md was measured)
#   EPISODES       episodes per cell (default 50), seeds SEED.. (default 100000, the test seeds)
#   DELAYS         injected --latency_ms values (default "0 200 400")
#   MODES          columns to run (default "sync latest average guided trained")
#   REPLAN         --replan_steps of every column (default 8, the bundled model's)
#   PARALLEL       cells run at once against the servers (default 4)
#   OUT            output folder (default out/rtc-eval)
#   BUILD_DIR      build folder holding stwam-server and stwam-sim (default build/release)
#   SERVER_FLAGS   extra stwam-server flags (default --num_threads=2)
#   PYTHON         interpreter for the table and chart (default python3; the chart needs python3-pil)
set -euo pipefail
cd "$(dirname "$0")/.."
BUILD_DIR=${BUILD_DIR:-build/release}
MODEL_DIR=${MODEL_DIR:-models/default}
RTC_MODEL_DIR=${RTC_MODEL_DIR:-out/rtc-trained}
TASK=${TASK:-open_drawer}
EPISODES=${EPISODES:-50}
SEED=${SEED:-100000}
DELAYS=${DELAYS:-"0 200 400"}
MODES=${MODES:-"sync latest average guided trained"}
REPLAN=${REPLAN:-8}
PARALLEL=${PARALLEL:-4}
OUT=${OUT:-out/rtc-eval}
for bin in server/stwam-server client/stwam-sim; do
  [ -x "$BUILD_DIR/$bin" ] || { echo "missing $BUILD_DIR/$bin: build it first (cmake --build $BUILD_DIR)"; exit 1; }
done
if [[ " $MODES " == *" trained "* ]] && [ ! -f "$RTC_MODEL_DIR/config.json" ]; then
  echo "[rtc-eval] no $RTC_MODEL_DIR/config.json: skipping the training-time RTC column"
  echo "           (train one: stwam-train --init=$MODEL_DIR --rtc_max_delay=$REPLAN ... --out=$RTC_MODEL_DIR)"
  MODES=${MODES//trained/}
fi
mkdir -p "$OUT"
SERVER_PIDS=()
trap 'for p in "${SERVER_PIDS[@]}"; do kill -TERM "$p" 2>/dev/null || true; done; wait' EXIT

# start_server NAME MODEL_DIR: serves the model on a free port and prints the port.
start_server() {
  rm -f "$OUT/$1.ports.json"
  "$BUILD_DIR/server/stwam-server" --model_dir="$2" --listen=127.0.0.1:0 --metrics_listen=127.0.0.1:0 \
    --port_file="$OUT/$1.ports.json" ${SERVER_FLAGS:---num_threads=2} >"$OUT/$1.server.log" 2>&1 &
  SERVER_PIDS+=($!)
  for _ in $(seq 1 300); do
    [ -s "$OUT/$1.ports.json" ] && break
    kill -0 "${SERVER_PIDS[-1]}" 2>/dev/null || { cat "$OUT/$1.server.log" >&2; exit 1; }
    sleep 0.2
  done
  sed -E 's/.*"grpc_port":([0-9]+).*/\1/' "$OUT/$1.ports.json"
}
start_server default "$MODEL_DIR" >"$OUT/default.port"
PORT=$(cat "$OUT/default.port")
if [[ " $MODES " == *" trained "* ]]; then
  start_server trained "$RTC_MODEL_DIR" >"$OUT/trained.port"
  RTC_PORT=$(cat "$OUT/trained.port")
fi

# run_cell MODE DELAY
run_cell() {
  local mode=$1 delay=$2 port=$PORT flags=()
  case $mode in
    sync) ;;
    latest) flags=(--prefetch --track_delay) ;;
    average) flags=(--prefetch --track_delay --aggregation=average) ;;
    guided) flags=(--prefetch --track_delay --rtc) ;;
    trained) flags=(--prefetch --track_delay --rtc) port=$RTC_PORT ;;
    *) echo "unknown mode $mode" >&2; return 2 ;;
  esac
  "$BUILD_DIR/client/stwam-sim" --server="127.0.0.1:$port" --task="$TASK" --episodes="$EPISODES" --seed="$SEED" \
    --replan_steps="$REPLAN" --latency_ms="$delay" "${flags[@]}" --summary_json="$OUT/${mode}_$delay.json" \
    >"$OUT/${mode}_$delay.log" 2>&1
  echo "[rtc-eval] done $mode ${delay} ms: $(grep -E "^all " "$OUT/${mode}_$delay.log" || tail -1 "$OUT/${mode}_$delay.log")"
}

start=$(date +%s)
cells=()
for delay in $DELAYS; do for mode in $MODES; do cells+=("$mode $delay"); done; done
echo "[rtc-eval] ${#cells[@]} cells x $EPISODES episodes of $TASK, $PARALLEL at a time (logs in $OUT)"
running=0
for cell in "${cells[@]}"; do
  run_cell $cell &
  running=$((running + 1))
  if [ "$running" -ge "$PARALLEL" ]; then
    wait -n
    running=$((running - 1))
  fi
done
while [ "$running" -gt 0 ]; do wait -n || true; running=$((running - 1)); done
echo "[rtc-eval] cells finished in $(( $(date +%s) - start )) s"
"${PYTHON:-python3}" scripts/rtc_table.py "$OUT" "$TASK" "$REPLAN" "$DELAYS" "$MODES"
