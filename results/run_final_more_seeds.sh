#!/usr/bin/env bash
# Pendulum seeds 5-9 with the final defaults (same commit as run_final.sh).
set -e
cd "$(dirname "$0")/.."
export OMP_NUM_THREADS=1 PYTHONWARNINGS=ignore PYTHONPATH="$PWD"
PY=${PY:-.venv/bin/python}
$PY scripts/check_targets.py --env Pendulum-v1 --threshold -200 --episodes 8 --seeds 5 6 7 8 9 \
    --out results/pendulum_final.jsonl
