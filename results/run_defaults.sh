#!/usr/bin/env bash
# The new defaults (hyperparameter penalty, keep_incumbent) on MountainCar seeds 0-4, beside the
# penalty alone; then Pendulum seeds 5-9 with the defaults. 8 episodes, 2 workers, 1 thread.
# Run from a snapshot worktree of the commit under test:
#   git worktree add --detach /work/exp3 <commit> && cd /work/exp3 && bash results/run_defaults.sh
set -e
cd "$(dirname "$0")/.."
export OMP_NUM_THREADS=1 PYTHONWARNINGS=ignore PYTHONPATH="$PWD"
PY=${PY:-.venv/bin/python}
M="--env MountainCarContinuous-v0 --threshold 90 --episodes 8 --seeds 0 1 2 3 4"
$PY scripts/check_targets.py $M --out results/mountaincar_defaults.jsonl
$PY scripts/check_targets.py $M --set keep_incumbent=false --out results/mountaincar_hypcurb.jsonl
$PY scripts/check_targets.py --env Pendulum-v1 --threshold -200 --episodes 8 --seeds 5 6 7 8 9 \
    --out results/pendulum_defaults.jsonl
