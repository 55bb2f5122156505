#!/usr/bin/env bash
# MountainCar, 8 episodes: imagined_termination=true with reward_prior_check (the default),
# seeds 0-4; then the defaults on fresh seeds 10-14. 2 workers, 1 thread each. From a
# snapshot worktree:
#   git worktree add --detach /work/expN <commit> && cd /work/expN && \
#       PY=/work/main/.venv/bin/python bash results/run_mc_termination_check.sh
set -e
cd "$(dirname "$0")/.."
export OMP_NUM_THREADS=1 PYTHONWARNINGS=ignore PYTHONPATH="$PWD"
PY=${PY:-.venv/bin/python}
$PY scripts/check_targets.py --env MountainCarContinuous-v0 --threshold 90 --episodes 8 \
    --seeds 0 1 2 3 4 --set imagined_termination=true \
    --out results/mountaincar_termination_check.jsonl
$PY scripts/check_targets.py --env MountainCarContinuous-v0 --threshold 90 --episodes 8 \
    --seeds 10 11 12 13 14 --out results/mountaincar_defaults_seeds10-14.jsonl
