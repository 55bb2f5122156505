#!/usr/bin/env bash
# MountainCar seeds 10-14, 8 episodes, with the hand-set reward prior throughout
# (reward_prior_check=None, the previous default): the pair of the defaults' run of
# run_mc_termination_check.sh (its second line). 2 workers, 1 thread each. From a snapshot
# worktree:
#   git worktree add --detach /work/expN <commit> && cd /work/expN && \
#       PY=/work/main/.venv/bin/python bash results/run_mc_handset_seeds10-14.sh
set -e
cd "$(dirname "$0")/.."
export OMP_NUM_THREADS=1 PYTHONWARNINGS=ignore PYTHONPATH="$PWD"
PY=${PY:-.venv/bin/python}
$PY scripts/check_targets.py --env MountainCarContinuous-v0 --threshold 90 --episodes 8 \
    --seeds 10 11 12 13 14 --set reward_prior_check=null \
    --out results/mountaincar_handset_seeds10-14.jsonl
