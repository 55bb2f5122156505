#!/usr/bin/env bash
# Defaults after the function-keeping input renormalisation (agents/bps.py
# policy_input_normalization): Pendulum seeds 0-4 and MountainCar seeds 0-4, 8 episodes, then
# Pendulum with known reward and belief off, 5 episodes (compare results/pendulum_ablation.jsonl).
# 2 workers, 1 thread each. From a snapshot worktree:
#   git worktree add --detach /work/expN <commit> && cd /work/expN && bash results/run_renorm.sh
set -e
cd "$(dirname "$0")/.."
export OMP_NUM_THREADS=1 PYTHONWARNINGS=ignore PYTHONPATH="$PWD"
PY=${PY:-.venv/bin/python}
$PY scripts/check_targets.py --env Pendulum-v1 --threshold -200 --episodes 8 --seeds 0 1 2 3 4 \
    --out results/pendulum_renorm.jsonl
$PY scripts/check_targets.py --env Pendulum-v1 --threshold -200 --episodes 5 --seeds 0 1 2 3 4 \
    --out results/pendulum_renorm.jsonl --set 'reward="known"' belief_tracking=false belief_input=false
$PY scripts/check_targets.py --env MountainCarContinuous-v0 --threshold 90 --episodes 8 \
    --seeds 0 1 2 3 4 --out results/mountaincar_renorm.jsonl
