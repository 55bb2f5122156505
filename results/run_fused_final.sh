#!/usr/bin/env bash
# The defaults at the final kernel commit (b8826b6: fused history and update kernels), Pendulum
# and MountainCar seeds 0-4. 2 workers, 1 thread each. From a snapshot worktree:
#   git worktree add --detach /work/expN <commit> && cd /work/expN && \
#       PY=/work/main/.venv/bin/python bash results/run_fused_final.sh
set -e
cd "$(dirname "$0")/.."
export OMP_NUM_THREADS=1 PYTHONWARNINGS=ignore PYTHONPATH="$PWD"
PY=${PY:-.venv/bin/python}
$PY scripts/check_targets.py --env Pendulum-v1 --threshold -200 --episodes 8 \
    --seeds 0 1 2 3 4 --out results/pendulum_fused_final.jsonl
$PY scripts/check_targets.py --env MountainCarContinuous-v0 --threshold 90 --episodes 8 \
    --seeds 0 1 2 3 4 --out results/mountaincar_fused_final.jsonl
