#!/usr/bin/env bash
# The simulated data of the shipped checkpoint (MODEL_CARD.md) and of the held-out evaluation, reproducibly.
#   scripts/make_sim_data.sh [TRAIN_ROOT] [TEST_ROOT]     (defaults: data/sim and data/simtest)
# Training: 00-06 replay the first 150 frames of the real KITTI trajectories 00-06 (data/kitti/odometry-poses), 08-10 drive
# the bicycle model, 11-14 replay later stretches of 00, 02 and 05, 15-18 drive the bicycle model, 26-33 mix both;
# validation: 07 (seed 1, the trainer's selector of runs 1-4), 19 and 25 (seeds 2001-2002, added after run 3 to
# choose between runs; `--val 07,19,25`) and 39-42 (seeds 2003-2006, added for run 16); 43-48 training (run 17).
# Test: 21-24, seeds 3001-3004, used by no training run and no choice.
# 5550 training, 1350 validation, 800 retired-test (21-24) and 1400 test (50-56) frames: about 45 minutes for all on the 2-core AMD host of 2026-12-17
# (2 workers; tunnels and highways render at 3-4 frames/s, towns at 2-3).
set -euo pipefail
TRAIN=${1:-data/sim}
TEST=${2:-data/simtest}
POSES=${POSES:-data/kitti/odometry-poses}
DVLO=${DVLO:-.venv/bin/dvlo}
presets=(urban highway suburban suburban highway urban mixed)
for s in 0 1 2 3 4 5 6; do
  seq=$(printf %02d "$s")
  [ -f "$TRAIN/poses/$seq.txt" ] || "$DVLO" simulate --out "$TRAIN" --sequences "$seq" --frames 150 --seed 1 \
    --preset "${presets[$s]}" --trajectory "$POSES/$seq.txt" --workers 2
done
drive() {  # drive ROOT SEQ PRESET SEED: the kinematic bicycle model
  [ -f "$1/poses/$2.txt" ] || "$DVLO" simulate --out "$1" --sequences "$2" --frames 150 --seed "$4" --preset "$3" \
    --workers 2
}
# Bicycle-model drives: validation 07, training 08-10, 15-18 (added for more variety, after run 1) and 30-32 (run 4).
for spec in 07:mixed 08:urban 09:tunnel 10:suburban 15:urban 16:highway 17:suburban 18:tunnel \
    30:highway 31:tunnel 32:mixed; do
  drive "$TRAIN" "${spec%%:*}" "${spec#*:}" 1
done
# More training variety (run 1 overfit 00-10): stretches of the real trajectories further in, with the turns the
# first 150 frames lack (START is a 0-based frame index).
# Run 4 (its 3-finetune start had begun to overfit 2700 frames) added 26-29 and 33, again stretches further in.
replay() {  # replay ROOT SEQ SOURCE START PRESET SEED [FRAMES, default 150]
  local frames=${7:-150}
  if [ ! -f "$1/poses/$2.txt" ]; then
    slice=$(mktemp)
    sed -n "$(($4 + 1)),$(($4 + frames))p" "$POSES/$3.txt" > "$slice"
    "$DVLO" simulate --out "$1" --sequences "$2" --frames "$frames" --seed "$6" --preset "$5" --trajectory "$slice" \
      --workers 2
    rm -f "$slice"
  fi
}
# Run 15 (the shipped checkpoints under-turned: yaw gain 0.67 on 19) added 34-38, the 150-frame stretches of 00-06
# with the most heading change that overlap no stretch above nor validation 19 (279-183° of heading change each).
for spec in 11:00:1000:urban 12:02:2000:suburban 13:05:1200:mixed 14:00:3000:suburban \
    26:00:2000:urban 27:02:3500:suburban 28:05:2200:mixed 29:06:600:urban 33:01:500:highway \
    34:02:400:suburban 35:06:200:urban 36:05:400:mixed 37:00:3300:urban 38:01:900:highway; do
  IFS=: read -r seq src start preset <<< "$spec"
  replay "$TRAIN" "$seq" "$src" "$start" "$preset" 1
done
# Extra validation worlds (seeds used by no training sequence): 19 replays KITTI 03 from frame 300, 25 a highway.
replay "$TRAIN" 19 03 300 urban 2001
drive "$TRAIN" 25 highway 2002
# Four more validation drives (added for run 16, 2026-12-17: three sequences were a noisy selector), one per preset
# that 07, 19 and 25 lack or share, seeds 2003-2006: `--val 07,19,25,39-42`.
for spec in 39:urban:2003 40:suburban:2004 41:tunnel:2005 42:mixed:2006; do
  IFS=: read -r seq preset seed <<< "$spec"
  drive "$TRAIN" "$seq" "$preset" "$seed"
done
# Sharp-turn validation for the direct alignment's choices (2026-12-18; the validation above has no turn that
# --align under-turns): 60 and 61 replay the stretches of KITTI 00 with the sharpest 2-s turns that no other sequence
# replays (81° and 69° in 2 s, at 9.4 and 8.0 m/s), seeds 2007-2008.
replay "$TRAIN" 60 00 3550 mixed 2007
replay "$TRAIN" 61 00 650 urban 2008
# Run 17 (2026-12-17: in tunnels the network recalled one speed, and every tunnel drive above keeps one cruise speed):
# 43-46 drive the same straight tunnel at speeds that change every 2-4 s (scripts/straight_trajectory.py, seeds
# 1-4; the simulator lays tunnels only under straight replayed paths), 47-48 replay KITTI 01's highway further in.
PYTHON=${PYTHON:-.venv/bin/python}
for s in 1 2 3 4; do
  seq=$((42 + s))
  if [ ! -f "$TRAIN/poses/$seq.txt" ]; then
    path=$(mktemp)
    "$PYTHON" scripts/straight_trajectory.py "$path" --frames 150 --seed "$s"
    "$DVLO" simulate --out "$TRAIN" --sequences "$seq" --frames 150 --seed 1 --preset tunnel --trajectory "$path" \
      --workers 2
    rm -f "$path"
  fi
done
replay "$TRAIN" 47 01 750 highway 1
replay "$TRAIN" 48 00 4300 highway 1
for spec in 21:3001:urban 22:3002:suburban 23:3003:highway 24:3004:tunnel; do
  IFS=: read -r seq seed preset <<< "$spec"
  [ -f "$TEST/poses/$seq.txt" ] || "$DVLO" simulate --out "$TEST" --sequences "$seq" --frames 200 --seed "$seed" \
    --preset "$preset" --workers 2
done
# The test set of 2026-12-18 (21-24 guided choices of the direct alignment, so they are validation now): seeds
# 4001-4007, used nowhere else. 50-53 replay 200-frame stretches of KITTI 00, 02, 05, 03 that no other sequence
# replays, with the sharpest turning of what is left (202°, 252°, 190°, 59° of heading change); 54, 55 drive the
# bicycle model (highway, tunnel); 56 replays KITTI 01's highway from frame 200. Evaluated once per shipped checkpoint.
for spec in 50:00:2800:urban:4001 51:02:2500:suburban:4002 52:05:750:mixed:4003 53:03:600:suburban:4004 \
    56:01:200:highway:4007; do
  IFS=: read -r seq src start preset seed <<< "$spec"
  replay "$TEST" "$seq" "$src" "$start" "$preset" "$seed" 200
done
for spec in 54:4005:highway 55:4006:tunnel; do
  IFS=: read -r seq seed preset <<< "$spec"
  [ -f "$TEST/poses/$seq.txt" ] || "$DVLO" simulate --out "$TEST" --sequences "$seq" --frames 200 --seed "$seed" \
    --preset "$preset" --workers 2
done
