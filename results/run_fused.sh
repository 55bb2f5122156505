#!/usr/bin/env bash
# The defaults with the fused history kernel (round-off differs from the torch ops the earlier
# runs used), and Pendulum with incumbent_margin=2 (the candidate must beat the incumbent by
# two standard errors of the particle-wise difference). 2 workers, 1 thread each. From a
# snapshot worktree:
#   git worktree add --detach /work/expN <commit> && cd /work/expN && \
#       PY=/work/main/.venv/bin/python bash results/run_fused.sh
set -e
cd "$(dirname "$0")/.."
export OMP_NUM_THREADS=1 PYTHONWARNINGS=ignore PYTHONPATH="$PWD"
PY=${PY:-.venv/bin/python}
$PY scripts/check_targets.py --env Pendulum-v1 --threshold -200 --episodes 8 \
    --seeds 0 1 2 3 4 --out results/pendulum_fused.jsonl
$PY scripts/check_targets.py --env Pendulum-v1 --threshold -200 --episodes 8 \
    --seeds 10 11 12 13 14 --out results/pendulum_margin.jsonl --set incumbent_margin=2.0
$PY scripts/check_targets.py --env MountainCarContinuous-v0 --threshold 90 --episodes 8 \
    --seeds 0 1 2 3 4 --out results/mountaincar_fused.jsonl
$PY scripts/check_targets.py --env Pendulum-v1 --threshold -200 --episodes 8 \
    --seeds 0 1 2 3 4 --out results/pendulum_margin.jsonl --set incumbent_margin=2.0
