#!/usr/bin/env bash
# keep_incumbent on, 5 seeds, 8 episodes, both tasks; 2 workers, 1 thread each.
# Run from a snapshot worktree of the commit under test, e.g.
#   git worktree add --detach /work/exp 1c3c49d && cd /work/exp && bash results/run_incumbent.sh
set -e
cd "$(dirname "$0")/.."
export OMP_NUM_THREADS=1 PYTHONWARNINGS=ignore PYTHONPATH="$PWD"
PY=${PY:-.venv/bin/python}
$PY scripts/check_targets.py --env MountainCarContinuous-v0 --threshold 90 --episodes 8 \
    --seeds 0 1 2 3 4 --set keep_incumbent=true --out results/mountaincar_incumbent.jsonl
$PY scripts/check_targets.py --env Pendulum-v1 --threshold -200 --episodes 8 \
    --seeds 0 1 2 3 4 --set keep_incumbent=true incumbent_horizon=200 \
    --out results/pendulum_incumbent200.jsonl
