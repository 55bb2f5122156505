#!/usr/bin/env bash
# Pendulum stays-solved: the thesis config with a larger CMA-ES budget per epoch (1 worker,
# 1 torch thread; the other core was used for development while it ran).
set -e
cd "$(dirname "$0")/.."
export OMP_NUM_THREADS=1 PYTHONWARNINGS=ignore
.venv/bin/python scripts/check_targets.py --env Pendulum-v1 --threshold -200 --episodes 8 --seeds 0 1 2 3 4 --workers 1 --out results/pendulum_budget.jsonl --set 'cmaes={"generations": 150}'
