#!/usr/bin/env bash
# Learning targets with the default engine (float32 history, float64 rerun where float32 is not
# trusted) and, for comparison, the all-float64 engine. 2 workers, 1 torch thread each.
set -e
cd "$(dirname "$0")/.."
export OMP_NUM_THREADS=1 PYTHONWARNINGS=ignore
.venv/bin/python scripts/check_targets.py --env Pendulum-v1 --threshold -200 --episodes 8 --seeds 0 1 2 3 4 --out results/pendulum_f32.jsonl
.venv/bin/python scripts/check_targets.py --env MountainCarContinuous-v0 --threshold 90 --episodes 8 --seeds 0 1 2 3 4 --out results/mountaincar_f32.jsonl
.venv/bin/python scripts/check_targets.py --env Pendulum-v1 --threshold -200 --episodes 8 --seeds 0 1 2 3 4 --out results/pendulum_f64.jsonl --set 'rollout_dtype="float64"'
