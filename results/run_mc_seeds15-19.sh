#!/usr/bin/env bash
# MountainCar seeds 15-19, 8 episodes: the defaults (reward_prior_check=5) and the hand-set
# reward prior throughout (reward_prior_check=null) side by side. 2 workers, 1 thread each.
# From a snapshot worktree:
#   git worktree add --detach /work/expN <commit> && cd /work/expN && \
#       PY=/work/main/.venv/bin/python bash results/run_mc_seeds15-19.sh
set -e
cd "$(dirname "$0")/.."
export OMP_NUM_THREADS=1 PYTHONWARNINGS=ignore PYTHONPATH="$PWD"
PY=${PY:-.venv/bin/python}
$PY scripts/check_targets.py --env MountainCarContinuous-v0 --threshold 90 --episodes 8 \
    --seeds 15 16 17 18 19 --out results/mountaincar_defaults_seeds15-19.jsonl
$PY scripts/check_targets.py --env MountainCarContinuous-v0 --threshold 90 --episodes 8 \
    --seeds 15 16 17 18 19 --set reward_prior_check=null \
    --out results/mountaincar_handset_seeds15-19.jsonl
