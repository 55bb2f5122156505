#!/usr/bin/env bash
# MountainCar with reward_features=150 (thesis: 50), defaults otherwise (reward_prior_check=5),
# seeds 0-4, 8 episodes. 2 workers, 1 thread each. From a snapshot worktree:
#   git worktree add --detach /work/expN <commit> && cd /work/expN && \
#       PY=/work/main/.venv/bin/python bash results/run_mc_reward_features.sh
set -e
cd "$(dirname "$0")/.."
export OMP_NUM_THREADS=1 PYTHONWARNINGS=ignore PYTHONPATH="$PWD"
PY=${PY:-.venv/bin/python}
$PY scripts/check_targets.py --env MountainCarContinuous-v0 --threshold 90 --episodes 8 \
    --seeds 0 1 2 3 4 --set reward_features=150 --out results/mountaincar_reward_features150.jsonl
