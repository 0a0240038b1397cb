#!/usr/bin/env bash
# The simulated data of the shipped checkpoint (MODEL_CARD.md) and of the held-out evaluation, reproducibly.
#   scripts/make_sim_data.sh [TRAIN_ROOT] [TEST_ROOT]     (defaults: data/sim and data/simtest)
# Training: 00-06 replay the first 150 frames of the real KITTI trajectories 00-06 (../shared/data), 08-10 drive
# the bicycle model, 11-14 replay later stretches of 00, 02 and 05, 15-18 drive the bicycle model; 07 is the
# validation sequence. Test: 21-24, seeds 3001-3004, used by no training run.
# About 1 CPU-second a frame: ~45 min for the 2850 training frames and ~15 min for the 800 test frames on 2 cores.
set -euo pipefail
TRAIN=${1:-data/sim}
TEST=${2:-data/simtest}
POSES=${POSES:-../shared/data/kitti-odometry-poses}
DVLO=${DVLO:-.venv/bin/dvlo}
presets=(urban highway suburban suburban highway urban mixed)
for s in 0 1 2 3 4 5 6; do
  seq=$(printf %02d "$s")
  [ -f "$TRAIN/poses/$seq.txt" ] || "$DVLO" simulate --out "$TRAIN" --sequences "$seq" --frames 150 --seed 1 \
    --preset "${presets[$s]}" --trajectory "$POSES/$seq.txt" --workers 2
done
# Bicycle-model drives: validation 07, training 08-10 and (added for more variety, after run 1) 15-18.
for spec in 07:mixed 08:urban 09:tunnel 10:suburban 15:urban 16:highway 17:suburban 18:tunnel; do
  seq=${spec%%:*}
  [ -f "$TRAIN/poses/$seq.txt" ] || "$DVLO" simulate --out "$TRAIN" --sequences "$seq" --frames 150 --seed 1 \
    --preset "${spec#*:}" --workers 2
done
# More training variety (run 1 overfit 00-10): stretches of the real trajectories further in, with the turns the
# first 150 frames lack (START is a 0-based frame index).
for spec in 11:00:1000:urban 12:02:2000:suburban 13:05:1200:mixed 14:00:3000:suburban; do
  IFS=: read -r seq src start preset <<< "$spec"
  if [ ! -f "$TRAIN/poses/$seq.txt" ]; then
    slice=$(mktemp)
    sed -n "$((start + 1)),$((start + 150))p" "$POSES/$src.txt" > "$slice"
    "$DVLO" simulate --out "$TRAIN" --sequences "$seq" --frames 150 --seed 1 --preset "$preset" \
      --trajectory "$slice" --workers 2
    rm -f "$slice"
  fi
done
for spec in 21:3001:urban 22:3002:suburban 23:3003:highway 24:3004:tunnel; do
  IFS=: read -r seq seed preset <<< "$spec"
  [ -f "$TEST/poses/$seq.txt" ] || "$DVLO" simulate --out "$TEST" --sequences "$seq" --frames 200 --seed "$seed" \
    --preset "$preset" --workers 2
done
