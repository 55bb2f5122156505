#!/usr/bin/env bash
# BPS vs DDPG on MountainCarContinuous-v0, 3 seeds; DDPG capped at 50k env steps (its zoo
# budget is 300k, too long for this 2-core machine in one session).
set -e
cd "$(dirname "$0")/.."
export OMP_NUM_THREADS=1 PYTHONWARNINGS=ignore
.venv/bin/python scripts/compare.py --env MountainCarContinuous-v0 --agents bps --seeds 0 1 2 --episodes 4 --out results/compare_mountaincar
.venv/bin/python scripts/compare.py --env MountainCarContinuous-v0 --agents ddpg --seeds 0 1 2 --steps-budget 50000 --out results/compare_mountaincar
