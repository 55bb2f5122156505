#!/usr/bin/env bash
# MountainCar default settings with imagined particles ended at the goal
# (imagined_termination=true). 2 workers, 1 torch thread each.
set -e
cd "$(dirname "$0")/.."
export OMP_NUM_THREADS=1 PYTHONWARNINGS=ignore
.venv/bin/python scripts/check_targets.py --env MountainCarContinuous-v0 --threshold 90 --episodes 8 --seeds 0 1 2 3 4 --out results/mountaincar_termination.jsonl --set imagined_termination=true
