#!/usr/bin/env bash
# One CMA-ES restart per epoch from fresh weights (config.restarts=1), judged with the
# incumbent check's 200-step imagined return: Pendulum seeds 0-4 (then 5-9), 8 episodes.
# 2 workers, 1 thread each. From a snapshot worktree:
#   git worktree add --detach /work/expN <commit> && cd /work/expN && bash results/run_restarts.sh
set -e
cd "$(dirname "$0")/.."
export OMP_NUM_THREADS=1 PYTHONWARNINGS=ignore PYTHONPATH="$PWD"
PY=${PY:-.venv/bin/python}
$PY scripts/check_targets.py --env Pendulum-v1 --threshold -200 --episodes 8 --seeds 0 1 2 3 4 \
    --out results/pendulum_restarts.jsonl --set restarts=1
$PY scripts/check_targets.py --env Pendulum-v1 --threshold -200 --episodes 8 --seeds 5 6 7 8 9 \
    --out results/pendulum_restarts.jsonl --set restarts=1
# MountainCar, same setting (its default stays restarts=0 unless this says otherwise)
$PY scripts/check_targets.py --env MountainCarContinuous-v0 --threshold 90 --episodes 8 \
    --seeds 0 1 2 3 4 --out results/mountaincar_restarts.jsonl --set restarts=1
