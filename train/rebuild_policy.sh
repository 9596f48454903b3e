#!/usr/bin/env bash
# Rebuild models/lotus-nano (the learned 3D-LOTUS++ motion policy) from scratch: datasets, the fused
# cache, training, export, and the online comparison with the geometric policy.
#
#   bash train/rebuild_policy.sh [WORK_DIR]      (default WORK_DIR: results/lotus-nano)
#
# Steps resume where they stopped: the dataset builds skip finished episodes, the training run
# continues from WORK_DIR/run/last.pt. The new bundle goes to WORK_DIR/bundle; copy it over
# models/lotus-nano (and update its PROVENANCE.md) once its metrics are checked.
# Env: PYTHON (default .venv/bin/python), GONDOLA_RT (default .venv/bin/gondola-rt), EPISODES (online
# episodes per task, default 20), MINUTES (training time limit, default 38), QUANT (fp32 or int8,
# default fp32), SEED (training seed, default 2: the shipped run's), VIEWS (the turns in degrees the
# runtime runs the policy in and merges, stored in the manifest; default -20,-10,0,10,20, the
# shipped bundle's; 0 for the original's single run). The seed moves the online
# results a lot (the seed table in models/lotus-nano/PROVENANCE.md), so step 5 runs the validation
# scenes online first: compare a new run there, never on the test seeds, before it replaces the
# shipped bundle.
# About 1.6 h on 2 CPU cores: data 10 min, training 32-38 min, online (validation, then test) 40-50 min.
set -euo pipefail
cd "$(dirname "$0")/.."
WORK=${1:-results/lotus-nano}
PY=${PYTHON:-.venv/bin/python}
RT=${GONDOLA_RT:-.venv/bin/gondola-rt}
EPISODES=${EPISODES:-20}
MINUTES=${MINUTES:-38}
QUANT=${QUANT:-fp32}
SEED=${SEED:-2}
VIEWS=${VIEWS:--20,-10,0,10,20}
L1=pick_cube+0,push_button+0,put_cube_in_bowl+0,stack_blocks+0,open_drawer+0,slide_block+0
mkdir -p "$WORK"
export OMP_NUM_THREADS=1

# 1. data: every training variation, 16 episodes each (seeds 0..15); validation: level 1, seeds 5000..
"$RT" data build "$WORK/data_train" --all --episodes 16 --seed 0 --cell gembench4 --jobs 2 --quiet
"$RT" data build "$WORK/data_val" --variations "$L1" --episodes 3 --seed 5000 --cell gembench4 --jobs 1 --quiet

# 2. every keystep fused once (the runtime's fusion and policy input), targets replayed from the
# geometric policy (train/policy_data.py)
"$PY" -m train.policy_data "$WORK/data_train" --out "$WORK/train.npz"
"$PY" -m train.policy_data "$WORK/data_val" --out "$WORK/val.npz"

# 3. training (one CPU thread): the nano preset from random weights, 5 epochs, plain heatmap,
# stopping after MINUTES of training
RESUME=()
[[ -f "$WORK/run/last.pt" ]] && RESUME=(--resume)
"$PY" train/train_policy.py --train "$WORK/train.npz" --val "$WORK/val.npz" --out "$WORK/run" --preset nano \
    --epochs 5 --accum 8 --lr 1e-3 --rot-deg 20 --seed "$SEED" --threads 1 --max-minutes "$MINUTES" "${RESUME[@]}"

# 4. export the best epoch (by validation position error) as a policy-only bundle, run in VIEWS
rm -rf "$WORK/bundle"
E="$WORK/run/export"
"$PY" export/lotus/export_policy.py --policy "$E/model.pt" --policy-config "$E/config.yaml" \
    --text "$E/policy_text.npz" --out "$WORK/bundle" --quant "$QUANT" --threads 1 --views="$VIEWS"

# 5. online, the oracle planner: first the validation scenes (seeds 5000.., 20 per task), where runs
# are compared; then unseen test seeds 1000.. (training uses 0..15), the learned policy and the
# geometric one on the same scenes
"$RT" --sim --cell gembench4 --level 1 --episodes 20 --seed 5000 --ac 1,5 --planner oracle \
    --policy "$WORK/bundle" --jobs 1 --out "$WORK/online_lotus_val.json" --overwrite
"$RT" --sim --cell gembench4 --level 1 --episodes "$EPISODES" --seed 1000 --ac 1,5 --planner oracle \
    --policy "$WORK/bundle" --jobs 1 --out "$WORK/online_lotus.json" --overwrite
"$RT" --sim --cell gembench4 --level 1 --episodes "$EPISODES" --seed 1000 --ac 1,5 --planner oracle \
    --policy geometric --jobs 1 --out "$WORK/online_geometric.json" --overwrite
echo "rebuilt: $WORK/bundle (training: $WORK/run/summary.json; online: $WORK/online_lotus_val.json on validation," \
    "$WORK/online_lotus.json vs $WORK/online_geometric.json on test)"
