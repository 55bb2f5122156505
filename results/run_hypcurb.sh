#!/usr/bin/env bash
# Hyperparameter penalty on (the new default); Pendulum with and without keep_incumbent,
# MountainCar with a 10x smaller reward prior std (50 instead of the seed code's 500) with and
# without keep_incumbent, then MountainCar's default. 5 seeds, 8 episodes, 2 workers, 1 thread.
# Run from a snapshot worktree of the commit under test:
#   git worktree add --detach /work/exp2 <commit> && cd /work/exp2 && bash results/run_hypcurb.sh
set -e
cd "$(dirname "$0")/.."
export OMP_NUM_THREADS=1 PYTHONWARNINGS=ignore PYTHONPATH="$PWD"
PY=${PY:-.venv/bin/python}
P="--env Pendulum-v1 --threshold -200 --episodes 8 --seeds 0 1 2 3 4"
M="--env MountainCarContinuous-v0 --threshold 90 --episodes 8 --seeds 0 1 2 3 4"
$PY scripts/check_targets.py $P --out results/pendulum_hypcurb.jsonl
$PY scripts/check_targets.py $P --set keep_incumbent=true incumbent_horizon=200 \
    --out results/pendulum_hypcurb_incumbent200.jsonl
$PY scripts/check_targets.py $M --set keep_incumbent=true 'reward_prior={"prior_std": 50}' \
    --out results/mountaincar_hypcurb_incumbent_prior50.jsonl
$PY scripts/check_targets.py $M --set 'reward_prior={"prior_std": 50}' \
    --out results/mountaincar_hypcurb_prior50.jsonl
$PY scripts/check_targets.py $M --out results/mountaincar_hypcurb.jsonl
