#!/usr/bin/env bash
# The final defaults (hyperparameter penalty; keep_incumbent from the second policy search on)
# on both tasks, seeds 0-4, 8 episodes, 2 workers, 1 thread each. Run from a snapshot
# worktree of the commit under test:
#   git worktree add --detach /work/exp4 <commit> && cd /work/exp4 && bash results/run_final.sh
set -e
cd "$(dirname "$0")/.."
export OMP_NUM_THREADS=1 PYTHONWARNINGS=ignore PYTHONPATH="$PWD"
PY=${PY:-.venv/bin/python}
$PY scripts/check_targets.py --env Pendulum-v1 --threshold -200 --episodes 8 --seeds 0 1 2 3 4 \
    --out results/pendulum_final.jsonl
$PY scripts/check_targets.py --env MountainCarContinuous-v0 --threshold 90 --episodes 8 \
    --seeds 0 1 2 3 4 --out results/mountaincar_final.jsonl
# Pendulum seeds 5-9, appended to the same file; run at the same commit as a separate script
# (run_final_more_seeds.sh, folded in here afterwards; log in run_final_more_seeds.log)
$PY scripts/check_targets.py --env Pendulum-v1 --threshold -200 --episodes 8 --seeds 5 6 7 8 9 \
    --out results/pendulum_final.jsonl
