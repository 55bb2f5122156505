#!/usr/bin/env bash
# MountainCar with P = 15 particles (thesis: 7), defaults otherwise, seeds 0-4, 8 episodes.
# 2 workers, 1 thread each. From a snapshot worktree:
#   git worktree add --detach /work/expN <commit> && cd /work/expN && \
#       PY=/work/main/.venv/bin/python bash results/run_mc_particles.sh
set -e
cd "$(dirname "$0")/.."
export OMP_NUM_THREADS=1 PYTHONWARNINGS=ignore PYTHONPATH="$PWD"
PY=${PY:-.venv/bin/python}
$PY scripts/check_targets.py --env MountainCarContinuous-v0 --threshold 90 --episodes 8 \
    --seeds 0 1 2 3 4 --set particles=15 --out results/mountaincar_particles15.jsonl
