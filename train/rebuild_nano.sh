#!/usr/bin/env bash
# Rebuild models/gondola-nano from scratch: datasets, three training stages, int8 export, offline and online metrics.
#
#   bash train/rebuild_nano.sh [WORK_DIR]        (default WORK_DIR: results/gondola-nano)
#
# Steps resume where they stopped: the dataset builds skip finished episodes, each training stage
# continues from its train_state.pt. The new bundle goes to WORK_DIR/bundle; copy it over
# models/gondola-nano (and update its PROVENANCE.md) once its metrics are checked.
# Env: PYTHON (default .venv/bin/python), GONDOLA_RT (default .venv/bin/gondola-rt), EPISODES (online
# episodes per task, default 5, as docs/results.md). About 4.5 hours on 2 CPU cores (the three training
# stages about 50 + 60 + 85 minutes).
set -euo pipefail
cd "$(dirname "$0")/.."
WORK=${1:-results/gondola-nano}
PY=${PYTHON:-.venv/bin/python}
RT=${GONDOLA_RT:-.venv/bin/gondola-rt}
EPISODES=${EPISODES:-5}
L1=pick_cube+0,push_button+0,put_cube_in_bowl+0,stack_blocks+0,open_drawer+0,slide_block+0
mkdir -p "$WORK"

# 1. data: every training variation, 8 episodes each (seeds 0..); validation: level 1, seeds 5000..
"$RT" data build "$WORK/data_train" --all --episodes 8 --seed 0 --cell gembench4 --jobs 1 --quiet
"$RT" data build "$WORK/data_val" --variations "$L1" --episodes 3 --seed 5000 --cell gembench4 --jobs 1 --quiet

# 2. training (one CPU thread: on a shared 2-core machine two threads were several times slower).
# Stage 1, from random weights: 5 epochs of 365 steps on the 8-episode set, SAM2 at 256 px, the
# auxiliary phrase loss at weight 2 (docs/training.md)
RESUME=()
[[ -f "$WORK/run/train_state.pt" ]] && RESUME=(--resume)
"$PY" -m train.train_planner --data "$WORK/data_train" --val-data "$WORK/data_val" --out "$WORK/run" \
    --epochs 5 --batch-size 8 --lr 1e-3 --seed 0 --threads 1 --val-max 48 --phrase-weight 2 "${RESUME[@]}"

# A later stage: the previous set copied and grown to EPISODES per variation (the build keeps the
# episodes it has), then every weight trained from the previous stage's checkpoint
grow_and_train() {  # FROM_DATA DATA EPISODES INIT_RUN RUN train_planner-args...
    local from=$1 data=$2 episodes=$3 init=$4 run=$5
    shift 5
    [[ -d "$WORK/$data" ]] || cp -r "$WORK/$from" "$WORK/$data"
    "$RT" data build "$WORK/$data" --all --episodes "$episodes" --seed 0 --cell gembench4 --jobs 2 --quiet
    local resume=()
    [[ -f "$WORK/$run/train_state.pt" ]] && resume=(--resume)
    "$PY" -m train.train_planner --mode full --init-checkpoint "$WORK/$init/checkpoint" --data "$WORK/$data" \
        --val-data "$WORK/data_val" --out "$WORK/$run" --batch-size 8 --threads 1 --val-max 48 --phrase-weight 2 \
        "$@" "${resume[@]}"
}
# Stage 2: 16 episodes per variation (seeds 0..15; the first 8 are stage 1's), 3 epochs of 764 steps
# at half the peak rate
grow_and_train data_train data_train16 16 run run2 --epochs 3 --lr 5e-4 --seed 1
# Stage 3: 32 episodes per variation (seeds 0..31), 2 epochs of 1562 steps at lr 4e-4, at most 80 min
grow_and_train data_train16 data_train32 32 run2 run3 --epochs 2 --lr 4e-4 --seed 2 --max-minutes 80
# 3. export (int8) and the runtime's offline metrics on the held-out seeds
"$PY" export/to_onnx.py --checkpoint "$WORK/run3/checkpoint" --out "$WORK/bundle" --quant int8 --threads 1 --overwrite
"$PY" -m train.eval_onnx "$WORK/bundle" "$WORK/data_val" --threads 1 --quiet --out "$WORK/offline.json"

# 4. online: level 1 in the stand-in, the bundle and the oracle on the same seeds, 1000.. (the
# training episodes use seeds 0..31 of each variation, the validation set 5000..)
"$RT" --sim --cell gembench4 --level 1 --episodes "$EPISODES" --seed 1000 --ac 1 --jobs 2 --planner "$WORK/bundle" \
    --out "$WORK/online_nano.json" --overwrite
"$RT" --sim --cell gembench4 --level 1 --episodes "$EPISODES" --seed 1000 --ac 1 --planner oracle \
    --out "$WORK/online_oracle.json" --overwrite
echo "rebuilt: $WORK/bundle (offline: $WORK/offline.json; online: $WORK/online_nano.json vs $WORK/online_oracle.json)"
