#!/usr/bin/env bash
# MountainCar seeds 5-9, 8 episodes: reward_prior_check=5 and the defaults (None) side by side.
# 2 workers, 1 thread each. From a snapshot worktree:
#   git worktree add --detach /work/expN <commit> && cd /work/expN && \
#       PY=/work/main/.venv/bin/python bash results/run_reward_check_seeds5-9.sh
set -e
cd "$(dirname "$0")/.."
export OMP_NUM_THREADS=1 PYTHONWARNINGS=ignore PYTHONPATH="$PWD"
PY=${PY:-.venv/bin/python}
$PY scripts/check_targets.py --env MountainCarContinuous-v0 --threshold 90 --episodes 8 \
    --seeds 5 6 7 8 9 --set reward_prior_check=5.0 --out results/mountaincar_reward_check.jsonl
$PY scripts/check_targets.py --env MountainCarContinuous-v0 --threshold 90 --episodes 8 \
    --seeds 5 6 7 8 9 --out results/mountaincar_defaults_seeds5-9.jsonl
