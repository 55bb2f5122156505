#!/usr/bin/env bash
# The MountainCar line of results/run_restarts.sh, run in the same worktree after its
# Pendulum lines had finished.
set -e
cd "$(dirname "$0")/.."
export OMP_NUM_THREADS=1 PYTHONWARNINGS=ignore PYTHONPATH="$PWD"
PY=${PY:-.venv/bin/python}
$PY scripts/check_targets.py --env MountainCarContinuous-v0 --threshold 90 --episodes 8 \
    --seeds 0 1 2 3 4 --out results/mountaincar_restarts.jsonl --set restarts=1
