#!/usr/bin/env bash
# Pendulum seed 1 (the seed that does not reach -200): train 6 episodes, then diagnose.
set -e
cd "$(dirname "$0")/.."
export OMP_NUM_THREADS=1 PYTHONWARNINGS=ignore
rm -rf results/diagnose_runs
.venv/bin/python scripts/train.py --env Pendulum-v1 --seed 1 --episodes 6 --logdir results/diagnose_runs --quiet
.venv/bin/python scripts/diagnose.py results/diagnose_runs/*/agent.pt --episodes 10
