#!/usr/bin/env bash
# How results/lerobot/ was made (run from the repository root; LeRobot venv: make lerobot-venv).
# 1. Train (<= 58 min wall, one torch thread): runs/lerobot_policy/pretrained_model
# 2. Evaluate it unguided and with every rule on both layouts, 50 and 200 runs per cell, and
#    the shipped policy's 50-run cells on the same machine at the same time, one thread each.
# 3. Tabulate beside the shipped policy's cells (results/table1_200/ldmg for 200 runs).
set -euo pipefail
LR="${LEROBOT_VENV:-$HOME/.cache/ldmg/venv-lerobot}/bin/python"
MAIN="${MAIN_PY:-.venv/bin/python}"
export PYTHONPATH=src OMP_NUM_THREADS=1
METHODS=none,positive,additive,perp_neg,ldmg,ldmg_inflow
CKPT=runs/lerobot_policy/pretrained_model

if [ "${1:-}" = train ]; then
  "$LR" -m ldmg.cubes.lerobot_train --data data/cubes.zarr --out runs/lerobot_policy \
    --steps 5000 --minutes 58 --checkpoint-every 500
  exit
fi
if [ "${1:-}" = eval ]; then
  EV=(-m ldmg.cli eval --methods "$METHODS" --seed 0 --threads 1 --no-progress)
  "$LR" "${EV[@]}" --layout cube_blockade --layout diagonal --runs 50 \
    --policy "lerobot:$CKPT" --out runs/lerobot_eval50 &
  "$LR" "${EV[@]}" --layout cube_blockade --runs 200 --policy "lerobot:$CKPT" \
    --out runs/lerobot_eval200_cube_blockade &
  "$LR" "${EV[@]}" --layout diagonal --runs 200 --policy "lerobot:$CKPT" \
    --out runs/lerobot_eval200_diagonal &
  "$MAIN" "${EV[@]}" --layout cube_blockade --layout diagonal --runs 50 --out runs/shipped_eval50 &
  wait
  exit
fi
if [ "${1:-}" = table ]; then
  python3 results/lerobot/make_table.py --lerobot runs/lerobot_eval50 \
    --lerobot200 runs/lerobot_eval200_cube_blockade runs/lerobot_eval200_diagonal \
    --shipped50 runs/shipped_eval50/results.json \
    --shipped200 results/table1_200/ldmg/results.json --header results/lerobot/header.md
  exit
fi
echo "usage: results/lerobot/run.sh train|eval|table" >&2
exit 2
