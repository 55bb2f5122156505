#!/usr/bin/env bash
# MountainCar default settings (float64 history) with this session's engine; 2 workers.
set -e
cd "$(dirname "$0")/.."
export OMP_NUM_THREADS=1 PYTHONWARNINGS=ignore
while pgrep -f run_engine_f32.sh > /dev/null; do sleep 5; done
.venv/bin/python scripts/check_targets.py --env MountainCarContinuous-v0 --threshold 90 --episodes 8 --seeds 0 1 2 3 4 --out results/mountaincar_f64.jsonl
