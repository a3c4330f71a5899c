#!/usr/bin/env bash
# The README's main command: installs the Debian packages, builds the server and the MuJoCo
# simulator client, serves the bundled default model (models/default) and runs simulated
# episodes of every task against it, printing the success table and where the videos are.
#   EPISODES   episodes per task (default 10)
#   OUT        output folder (default out/demo)
#   BUILD_DIR  build folder (default build/release)
#   SIM_FLAGS  extra stwam-sim flags, e.g. "--shift=lighting --shift_strength=0.7"
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup-debian.sh
BUILD_DIR=${BUILD_DIR:-build/release}
OUT=${OUT:-out/demo}
EPISODES=${EPISODES:-10}
cmake -S . -B "$BUILD_DIR" -G Ninja -DCMAKE_BUILD_TYPE=Release -DSTWAM_BUILD_TESTS=OFF >/dev/null
cmake --build "$BUILD_DIR" --target stwam-server stwam-sim
mkdir -p "$OUT"
rm -f "$OUT/ports.json"

# The server picks free ports and writes them to ports.json once it listens.
"$BUILD_DIR/server/stwam-server" --model_dir=models/default --listen=127.0.0.1:0 --metrics_listen=127.0.0.1:0 \
  --port_file="$OUT/ports.json" >"$OUT/server.log" 2>&1 &
SERVER_PID=$!
trap 'kill -TERM $SERVER_PID 2>/dev/null || true; wait $SERVER_PID 2>/dev/null || true' EXIT
for _ in $(seq 1 300); do
  [ -s "$OUT/ports.json" ] && break
  kill -0 $SERVER_PID 2>/dev/null || { echo "stwam-server exited; see $OUT/server.log"; cat "$OUT/server.log"; exit 1; }
  sleep 0.2
done
PORT=$(sed -E 's/.*"grpc_port":([0-9]+).*/\1/' "$OUT/ports.json")
METRICS=$(sed -E 's/.*"metrics_port":([0-9]+).*/\1/' "$OUT/ports.json")
echo "[demo] stwam-server (models/default) on 127.0.0.1:$PORT, metrics on http://127.0.0.1:$METRICS/metrics"

# stwam-sim waits for the server to report SERVING (model loaded and warmed up).
# shellcheck disable=SC2086
"$BUILD_DIR/client/stwam-sim" --server="127.0.0.1:$PORT" --task=all --episodes="$EPISODES" \
  --video="$OUT/videos" --summary_json="$OUT/summary.json" ${SIM_FLAGS:-}
echo
echo "[demo] videos (one MP4 per episode, cameras side by side): $OUT/videos/"
echo "[demo] per-episode results: $OUT/summary.json; server log: $OUT/server.log"
