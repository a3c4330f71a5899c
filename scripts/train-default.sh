#!/usr/bin/env bash
# Reproduces models/default: records scripted-expert demonstrations of every simulator task and
# trains the `demo` preset on them with stwam-train (CPU), its DINO encoder included (--train_dino).
# The bundled model was made with these same commands and settings (run by hand); see models/default/README.md
# for the time it took on a 2-core machine.
#   DEMOS      expert episodes per task (default 120, seeds 0..DEMOS-1)
#   DETOUR_DEMOS  extra open_drawer episodes with a detour, recovered by the expert (default 120, seeds 1000..)
#   DETOUR     --expert_detour of those episodes, metres (default 0.06)
#   NOISE      --expert_noise of the recording, metres (default 0: the bundled model; 0.006 measured, not better)
#   THREADS    stwam-train --threads (default 1, as the bundled model was trained; 2 is faster on an idle
#              2-core machine but not bit-identical)
#   CAMERA     camera width and height in pixels, a multiple of 32 (default 64, the demo preset's); other
#              sizes record at that size and train the preset with --config_patch setting both cameras
#              (front | wrist) to it
#   STEPS      optimisation steps of the first cosine schedule (default 1500)
#   STEPS2     steps of the second stage, a warm restart from the first stage's weights on the same data
#              (default 750; 0 skips it)
#   LR2        peak learning rate of the second stage (default 2e-4)
#   BATCH      batch size (default 16)
#   LR         peak learning rate (default 5e-4)
#   OUT        model directory to write (default models/default)
#   DATA       where the episodes are recorded (default out/demos)
#   BUILD_DIR  build folder (default build/release)
set -euo pipefail
cd "$(dirname "$0")/.."
BUILD_DIR=${BUILD_DIR:-build/release}
DEMOS=${DEMOS:-120}
DETOUR_DEMOS=${DETOUR_DEMOS:-120}
DETOUR=${DETOUR:-0.06}
THREADS=${THREADS:-1}
STEPS=${STEPS:-1500}
NOISE=${NOISE:-0}
BATCH=${BATCH:-16}
LR=${LR:-5e-4}
STEPS2=${STEPS2:-750}
LR2=${LR2:-2e-4}
OUT=${OUT:-models/default}
DATA=${DATA:-out/demos}
CAMERA=${CAMERA:-64}
# The VAE grid (CAMERA / 16) must split into the video stream's 2x2 patches; checked before anything is deleted.
if [ $((CAMERA % 32)) != 0 ] || [ "$CAMERA" -le 0 ]; then
  echo "CAMERA must be a positive multiple of 32, got $CAMERA"
  exit 1
fi
PATCH=()
if [ "$CAMERA" != 64 ]; then
  PATCH=(--config_patch="{\"image_height\":$CAMERA,\"image_width\":$((2 * CAMERA)),\"cameras\":[\
{\"name\":\"front\",\"height\":$CAMERA,\"width\":$CAMERA,\"x\":0,\"y\":0},\
{\"name\":\"wrist\",\"height\":$CAMERA,\"width\":$CAMERA,\"x\":$CAMERA,\"y\":0}]}")
fi
cmake -S . -B "$BUILD_DIR" -G Ninja -DCMAKE_BUILD_TYPE=Release -DSTWAM_BUILD_TESTS=OFF >/dev/null
cmake --build "$BUILD_DIR" --target stwam-sim stwam-train
start=$(date +%s)
rm -rf "$DATA"
# The model's camera layout: two CAMERA x CAMERA cameras side by side (front | wrist).
"$BUILD_DIR/client/stwam-sim" --policy=expert --task=all --episodes="$DEMOS" --seed=0 --camera_size="$CAMERA" \
  --expert_noise="$NOISE" --record="$DATA" | grep -E "^task|^all|^(pick|push|open)"
if [ "$DETOUR_DEMOS" -gt 0 ]; then
  # Appended to the same dataset: drawer episodes where the arm is pushed DETOUR metres off the path once and
  # the expert recovers (the learned policy's typical failure was overshooting the handle).
  "$BUILD_DIR/client/stwam-sim" --policy=expert --task=open_drawer --episodes="$DETOUR_DEMOS" --seed=1000 \
    --camera_size="$CAMERA" --expert_noise="$NOISE" --expert_detour="$DETOUR" --record="$DATA" | grep -E "^task|^open"
fi
echo "[train-default] recorded in $(( $(date +%s) - start )) s"
STAGE1=$OUT
[ "$STEPS2" -gt 0 ] && STAGE1=$OUT.stage1
"$BUILD_DIR/model/stwam-train" --data="$DATA" --preset=demo --out="$STAGE1" "${PATCH[@]}" --steps="$STEPS" \
  --batch_size="$BATCH" --lr="$LR" --warmup_steps=100 --video_frames=5 --checkpoint_every=250 --seed=0 \
  --threads="$THREADS" --train_dino
if [ "$STEPS2" -gt 0 ]; then
  # Second stage: a warm restart (a new warm-up and cosine) from the first stage's weights, same data and
  # therefore the same dataset statistics. It lifted the drawer from 74% to 83% (models/default/README.md, results).
  "$BUILD_DIR/model/stwam-train" --data="$DATA" --init="$STAGE1" --out="$OUT" --steps="$STEPS2" \
    --batch_size="$BATCH" --lr="$LR2" --warmup_steps=50 --video_frames=5 --checkpoint_every=250 --seed=0 \
    --threads="$THREADS" --train_dino
  # One losses.csv for both stages (the second renumbered after the first) and its curve.
  { cat "$STAGE1/losses.csv"; tail -n +2 "$OUT/losses.csv" | awk -F, -v off="$STEPS" 'BEGIN{OFS=","}{$1=$1+off; print}'; } \
    >"$OUT/losses.all.csv"
  mv "$OUT/losses.all.csv" "$OUT/losses.csv"
  "$BUILD_DIR/model/stwam-train" --plot_only --out="$OUT"
  rm -rf "$STAGE1"
fi
rm -f "$OUT/optimizer.pt"  # Only needed to resume; not shipped.
echo "[train-default] total $(( $(date +%s) - start )) s"
