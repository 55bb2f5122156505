#!/usr/bin/env bash
# Fresh seeds 10-14 for Pendulum-v1: the defaults (one restart per epoch) and, on the same
# seeds, restarts=0 (the previous defaults but for the function-keeping normalisation).
# 2 workers, 1 thread each. From a snapshot worktree:
#   git worktree add --detach /work/expN <commit> && cd /work/expN && bash results/run_restarts_confirm.sh
set -e
cd "$(dirname "$0")/.."
export OMP_NUM_THREADS=1 PYTHONWARNINGS=ignore PYTHONPATH="$PWD"
PY=${PY:-.venv/bin/python}
$PY scripts/check_targets.py --env Pendulum-v1 --threshold -200 --episodes 8 \
    --seeds 10 11 12 13 14 --out results/pendulum_defaults_seeds10-14.jsonl
$PY scripts/check_targets.py --env Pendulum-v1 --threshold -200 --episodes 8 \
    --seeds 10 11 12 13 14 --out results/pendulum_defaults_seeds10-14.jsonl --set restarts=0
