#!/usr/bin/env bash
# Reproduces models/default: records scripted-expert demonstrations of every simulator task and
# trains the `demo` preset on them with stwam-train (CPU), its DINO encoder included (--train_dino).
# The bundled model was made with these same commands and settings (run by hand); see models/default/README.md
# for the time it took on a 2-core machine.
#   DEMOS      expert episodes per task (default 120, seeds 0..DEMOS-1)
#   DETOUR_DEMOS  extra open_drawer episodes with a detour, recovered by the expert (default 120, seeds 1000..)
#   DETOUR     --expert_detour of those episodes, metres (default 0.06)
#   NOISE      --expert_noise of the recording, metres (default 0: the bundled model; 0.006 measured, not better)
#   THREADS    stwam-train --threads of the first two stages (default 1, as the bundled model was trained; 2 is
#              faster on an idle 2-core machine but not bit-identical)
#   THREADS3   stwam-train --threads of the third stage (default 2, as the bundled model was trained)
#   CAMERA     camera width and height in pixels, a multiple of 32 (default 64, the demo preset's); other
#              sizes record at that size and train the preset with --config_patch setting both cameras
#              (front | wrist) to it
#   STEPS      optimisation steps of the first cosine schedule (default 1500)
#   STEPS2     steps of the second stage, a warm restart from the first stage's weights on the same data
#              (default 750; 0 skips it)
#   LR2        peak learning rate of the second stage (default 2e-4)
#   STEPS3     steps of the third stage, a warm restart from the previous stage's weights on the
#              demonstrations plus SHIFT_COPIES re-recordings of them under visual shifts (default 1500; 0 skips it)
#   LR3        peak learning rate of the third stage (default 2e-4)
#   SHIFT_COPIES  re-recordings of the demonstrations for the third stage (default 1): the same seeds and therefore
#              the same trajectories, rendered under SHIFT at SHIFT_STRENGTH with --shift_seed=100+k for copy k
#   EXTRA_DEMOS  push and pick_place expert episodes added for the restarts after stage 3 (default 360 each, seeds
#              2000..2000+EXTRA_DEMOS-1, unshifted, appended after stage 3's episodes)
#   STEPS4     steps of each warm restart after stage 3, one stage per number, each from the one before with
#              --seed=0, 1, ... (default "3000 2500 2500 7000": stages 4 to 7; "" or STEPS3=0 skips them); they
#              draw each episode's first FIRST_STEPS steps FIRST_STEPS_WEIGHT times as often as its others
#              (defaults 4 and 150)
#   LR4, THREADS4  their peak learning rate (default 2e-4) and stwam-train --threads (default 2)
#   SHIFT_EVERY   each copy re-records every SHIFT_EVERY-th demonstration seed of every task and of the drawer
#              detours (default 2: seeds 0, 2, .., and 1000, 1002, ..; 1 re-records all of them)
#   SHIFT      visual shift of those copies (default compound: background, lighting, object colour, camera, noise)
#   SHIFT_STRENGTH  their shift strength (default 0.5)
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
THREADS3=${THREADS3:-2}
STEPS=${STEPS:-1500}
NOISE=${NOISE:-0}
BATCH=${BATCH:-16}
LR=${LR:-5e-4}
STEPS2=${STEPS2:-750}
LR2=${LR2:-2e-4}
STEPS3=${STEPS3:-1500}
LR3=${LR3:-2e-4}
STEPS4=${STEPS4-3000 2500 2500 7000}
EXTRA_DEMOS=${EXTRA_DEMOS:-360}
FIRST_STEPS=${FIRST_STEPS:-4}
FIRST_STEPS_WEIGHT=${FIRST_STEPS_WEIGHT:-150}
LR4=${LR4:-2e-4}
THREADS4=${THREADS4:-2}
SHIFT_COPIES=${SHIFT_COPIES:-1}
SHIFT_EVERY=${SHIFT_EVERY:-2}
SHIFT=${SHIFT:-compound}
SHIFT_STRENGTH=${SHIFT_STRENGTH:-0.5}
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
# record_demos EPISODES DETOUR_EPISODES [stwam-sim flags...]: the demonstrations, appended to DATA; the flags add
# a visual shift.
record_demos() {
  local episodes=$1 detours=$2
  shift 2
  "$BUILD_DIR/client/stwam-sim" --policy=expert --task=all --episodes="$episodes" --seed=0 --camera_size="$CAMERA" \
    --expert_noise="$NOISE" --record="$DATA" "$@" | grep -E "^task|^all|^(pick|push|open)"
  if [ "$detours" -gt 0 ]; then
    # Drawer episodes where the arm is pushed DETOUR metres off the path once and the expert recovers (the learned
    # policy's typical failure was overshooting the handle).
    "$BUILD_DIR/client/stwam-sim" --policy=expert --task=open_drawer --episodes="$detours" --seed=1000 \
      --camera_size="$CAMERA" --expert_noise="$NOISE" --expert_detour="$DETOUR" --record="$DATA" "$@" |
      grep -E "^task|^open"
  fi
}
# The model's camera layout: two CAMERA x CAMERA cameras side by side (front | wrist).
record_demos "$DEMOS" "$DETOUR_DEMOS"
echo "[train-default] recorded in $(( $(date +%s) - start )) s"
# Each stage writes OUT.stageN; the last one run is moved to OUT at the end.
LAST=1
[ "$STEPS2" -gt 0 ] && LAST=2
[ "$STEPS3" -gt 0 ] && LAST=3
read -r -a STEPS4_LIST <<<"$STEPS4"
[ "$STEPS3" -gt 0 ] || STEPS4_LIST=()  # the later stages continue from stage 3
[ "${#STEPS4_LIST[@]}" -gt 0 ] && LAST=$((3 + ${#STEPS4_LIST[@]}))
rm_stages() { rm -rf "$OUT".stage[0-9]*; }
rm_stages
train() {  # train STAGE STEPS LR WARMUP THREADS SEED [stwam-train flags...]
  local stage=$1 steps=$2 lr=$3 warmup=$4 threads=$5 seed=$6
  shift 6
  "$BUILD_DIR/model/stwam-train" --data="$DATA" --out="$OUT.stage$stage" --steps="$steps" --batch_size="$BATCH" \
    --lr="$lr" --warmup_steps="$warmup" --video_frames=5 --checkpoint_every=250 --seed="$seed" --threads="$threads" \
    --train_dino "$@"
  echo "[train-default] stage $stage done at $(( $(date +%s) - start )) s"
}
train 1 "$STEPS" "$LR" 100 "$THREADS" 0 --preset=demo "${PATCH[@]}"
PREV=1
if [ "$STEPS2" -gt 0 ]; then
  # Second stage: a warm restart (a new warm-up and cosine) from the first stage's weights, same data and
  # therefore the same dataset statistics. It lifted the drawer from 74% to 83% (models/default/README.md, results).
  train 2 "$STEPS2" "$LR2" 50 "$THREADS" 0 --init="$OUT.stage$PREV"
  PREV=2
fi
if [ "$STEPS3" -gt 0 ]; then
  # Third stage: the same kind of warm restart on the demonstrations plus re-recordings of them under visual shifts
  # (trajectories the demonstrations already hold; --keep_stats keeps stage 2's statistics). It lifted the drawer
  # under a changed background from 10% to 58% (models/default/README.md, results).
  for k in $(seq 1 "$SHIFT_COPIES"); do
    flags=(--camera_size="$CAMERA" --expert_noise="$NOISE" --record="$DATA" --shift="$SHIFT"
      --shift_strength="$SHIFT_STRENGTH" --shift_seed=$((100 + k)))
    echo "[train-default] copy $k: seeds 0, $SHIFT_EVERY, ... and 1000, $((1000 + SHIFT_EVERY)), ... under --shift=$SHIFT"
    # One episode per call: an episode depends only on its seed, so this records the same episodes, in task order.
    for task in pick_place push open_drawer; do
      for ((seed = 0; seed < DEMOS; seed += SHIFT_EVERY)); do
        "$BUILD_DIR/client/stwam-sim" --policy=expert --task="$task" --episodes=1 --seed="$seed" "${flags[@]}" \
          >/dev/null
      done
    done
    for ((seed = 1000; seed < 1000 + DETOUR_DEMOS; seed += SHIFT_EVERY)); do
      "$BUILD_DIR/client/stwam-sim" --policy=expert --task=open_drawer --episodes=1 --seed="$seed" \
        --expert_detour="$DETOUR" "${flags[@]}" >/dev/null
    done
  done
  train 3 "$STEPS3" "$LR3" 50 "$THREADS3" 0 --init="$OUT.stage$PREV" --keep_stats
  PREV=3
fi
if [ "$LAST" -gt 3 ]; then
  # Stages 4 and on: more push and pick-and-place demonstrations, and every episode's first steps drawn more often.
  # The first chunk decides where the gripper goes; drawn as often as the other steps, it stayed near the
  # demonstrations' average instead of reading the scene (models/default/README.md, honest reading).
  if [ "$EXTRA_DEMOS" -gt 0 ]; then
    for task in push pick_place; do
      "$BUILD_DIR/client/stwam-sim" --policy=expert --task="$task" --episodes="$EXTRA_DEMOS" --seed=2000 \
        --camera_size="$CAMERA" --expert_noise="$NOISE" --record="$DATA" | grep -E "^task|^(pick|push)"
    done
  fi
  for ((i = 0; i < ${#STEPS4_LIST[@]}; i++)); do
    train $((4 + i)) "${STEPS4_LIST[$i]}" "$LR4" 50 "$THREADS4" "$i" --init="$OUT.stage$PREV" --keep_stats \
      --first_steps="$FIRST_STEPS" --first_steps_weight="$FIRST_STEPS_WEIGHT"
    PREV=$((4 + i))
  done
fi
# One losses.csv for every stage run, each renumbered after the one before, and its curve.
offset=0
for ((stage = 1; stage <= LAST; stage++)); do
  [ -d "$OUT.stage$stage" ] || continue
  if [ "$stage" = 1 ]; then cat "$OUT.stage1/losses.csv"; else tail -n +2 "$OUT.stage$stage/losses.csv" |
    awk -F, -v off="$offset" 'BEGIN{OFS=","}{$1=$1+off; print}'; fi
  offset=$((offset + $(tail -n +2 "$OUT.stage$stage/losses.csv" | wc -l)))
done >"$OUT.losses.csv"
rm -rf "$OUT"
mv "$OUT.stage$LAST" "$OUT"
mv "$OUT.losses.csv" "$OUT/losses.csv"
"$BUILD_DIR/model/stwam-train" --plot_only --out="$OUT"
rm_stages
rm -f "$OUT/optimizer.pt"  # optimizer.pt only resumes; not shipped.
echo "[train-default] total $(( $(date +%s) - start )) s"
