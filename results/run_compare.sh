#!/usr/bin/env bash
# BPS vs the SB3 DDPG baseline on Pendulum-v1, 3 seeds (docs/compare_pendulum.png).
set -e
cd "$(dirname "$0")/.."
export OMP_NUM_THREADS=1 PYTHONWARNINGS=ignore
.venv/bin/python scripts/compare.py --env Pendulum-v1 --agents bps --seeds 0 1 2 --episodes 6 --out results/compare_pendulum
.venv/bin/python scripts/compare.py --env Pendulum-v1 --agents ddpg --seeds 0 1 2 --steps-budget 20000 --out results/compare_pendulum
