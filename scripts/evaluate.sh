#!/usr/bin/env bash
# Closed-loop evaluation of a served model: success per task, nominal and under every visual
# shift, with one MP4 per episode. Writes OUT/results.md (a markdown table) and per-shift JSON.
#   MODEL_DIR  model to serve (default models/default)
#   EPISODES   episodes per task and shift (default 50)
#   SHIFTS     shifts to run (default: none background lighting object_color camera noise compound)
#   STRENGTH   shift strength (default 0.5)
#   OUT        output folder (default out/eval)
#   BUILD_DIR  build folder holding stwam-server and stwam-sim (default build/release)
#   PARALLEL   1 = run the shifts concurrently (the server batches their queries); default 0
#   SEEDS      scene seeds: test (default; 100000+i, the protocol's, reported and never used to choose a model)
#              or validation (200000+i, for choosing between models, e.g. training seeds or checkpoints);
#              the demonstrations use seeds below 10000
#   MAX_STEPS  control steps before an episode counts as failed (default 250)
#   SERVER_FLAGS  extra stwam-server flags (default --num_threads=1: several simulators share the CPU)
set -euo pipefail
cd "$(dirname "$0")/.."
BUILD_DIR=${BUILD_DIR:-build/release}
MODEL_DIR=${MODEL_DIR:-models/default}
EPISODES=${EPISODES:-50}
SHIFTS=${SHIFTS:-"none background lighting object_color camera noise compound"}
STRENGTH=${STRENGTH:-0.5}
OUT=${OUT:-out/eval}
PARALLEL=${PARALLEL:-0}
MAX_STEPS=${MAX_STEPS:-250}
case "${SEEDS:-test}" in
  test) FIRST_SEED=100000 ;;
  validation) FIRST_SEED=200000 ;;
  *) echo "SEEDS must be test or validation, got '$SEEDS'"; exit 1 ;;
esac
for bin in server/stwam-server client/stwam-sim; do
  [ -x "$BUILD_DIR/$bin" ] || { echo "missing $BUILD_DIR/$bin: build it first (cmake --build $BUILD_DIR)"; exit 1; }
done
mkdir -p "$OUT"
rm -f "$OUT/ports.json"
"$BUILD_DIR/server/stwam-server" --model_dir="$MODEL_DIR" --listen=127.0.0.1:0 --metrics_listen=127.0.0.1:0 \
  --port_file="$OUT/ports.json" ${SERVER_FLAGS:---num_threads=1} >"$OUT/server.log" 2>&1 &
SERVER_PID=$!
trap 'kill -TERM $SERVER_PID 2>/dev/null || true; wait $SERVER_PID 2>/dev/null || true' EXIT
for _ in $(seq 1 300); do
  [ -s "$OUT/ports.json" ] && break
  kill -0 $SERVER_PID 2>/dev/null || { cat "$OUT/server.log"; exit 1; }
  sleep 0.2
done
PORT=$(sed -E 's/.*"grpc_port":([0-9]+).*/\1/' "$OUT/ports.json")
start=$(date +%s)
run_shift() {
  "$BUILD_DIR/client/stwam-sim" --server="127.0.0.1:$PORT" --task=all --episodes="$EPISODES" --seed="$FIRST_SEED" \
    --max_steps="$MAX_STEPS" --shift="$1" --shift_strength="$STRENGTH" --shift_seed=7 --video="$OUT/videos/$1" \
    --summary_json="$OUT/$1.json" >"$OUT/$1.log" 2>&1
}
pids=()
for shift in $SHIFTS; do
  echo "[eval] shift=$shift ($EPISODES episodes per task, log $OUT/$shift.log)"
  if [ "$PARALLEL" = 1 ]; then
    run_shift "$shift" &
    pids+=($!)
  else
    run_shift "$shift"
    grep -E "^(task|all|pick_place|push|open_drawer) " "$OUT/$shift.log" || true
  fi
done
for p in "${pids[@]}"; do wait "$p"; done
python3 - "$OUT" "$MODEL_DIR" "$STRENGTH" "${SEEDS:-test} seeds $FIRST_SEED+i" $SHIFTS <<'PY'
import json, sys, os
out, model, strength, seeds, shifts = sys.argv[1], sys.argv[2], sys.argv[3], sys.argv[4], sys.argv[5:]
res = {s: json.load(open(os.path.join(out, s + ".json"))) for s in shifts}
tasks = sorted({t for r in res.values() for t in r["tasks"]})
lines = [f"# Closed-loop success of `{model}` (stwam-sim through stwam-server)", "",
         f"Episodes per cell: see n; shift strength {strength}; {seeds}; videos under `videos/<shift>/`.", "",
         "| task | " + " | ".join(shifts) + " |", "|---|" + "---|" * len(shifts)]
for t in tasks + ["all"]:
    cells = []
    for s in shifts:
        r = res[s]["totals"] if t == "all" else res[s]["tasks"].get(t, {"episodes": 0, "successes": 0})
        n, k = r["episodes"], r["successes"]
        cells.append(f"{100.0 * k / n:.0f}% ({k}/{n})" if n else "-")
    lines.append(f"| {t} | " + " | ".join(cells) + " |")
# The milestones (client/sim/README.md): where the failures stop, per task and shift.
lines += ["", "Episodes that reached each milestone:", "", "| task: milestone | " + " | ".join(shifts) + " |",
          "|---|" + "---|" * len(shifts)]
for t in tasks:
    first = next(r["tasks"][t] for r in res.values() if t in r["tasks"])
    for m in first.get("milestones", {}):
        cells = []
        for s in shifts:
            r = res[s]["tasks"].get(t)
            cells.append(f'{r["milestones"][m]}/{r["episodes"]}' if r and m in r.get("milestones", {}) else "-")
        lines.append(f"| {t}: {m} | " + " | ".join(cells) + " |")
open(os.path.join(out, "results.md"), "w").write("\n".join(lines) + "\n")
print("\n".join(lines))
PY
echo "[eval] done in $(( $(date +%s) - start )) s: $OUT/results.md, videos in $OUT/videos/"
