#!/usr/bin/env bash
# Learning targets re-run after the float32-history engine became the default (2 workers,
# 1 torch thread each): MountainCar default settings, and Pendulum with the float64 engine for
# comparison with results/pendulum_f32.jsonl (run_visited.sh).
set -e
cd "$(dirname "$0")/.."
export OMP_NUM_THREADS=1 PYTHONWARNINGS=ignore
.venv/bin/python scripts/check_targets.py --env MountainCarContinuous-v0 --threshold 90 --episodes 8 --seeds 0 1 2 3 4 --out results/mountaincar_f32.jsonl
.venv/bin/python scripts/check_targets.py --env Pendulum-v1 --threshold -200 --episodes 8 --seeds 0 1 2 3 4 --out results/pendulum_f64.jsonl --set 'rollout_dtype="float64"'
