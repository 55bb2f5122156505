#!/usr/bin/env bash
# The learning-target experiments whose tables are in README.md (2 workers, 1 torch thread each).
set -e
cd "$(dirname "$0")/.."
PY=.venv/bin/python
export OMP_NUM_THREADS=1 PYTHONWARNINGS=ignore
$PY scripts/check_targets.py --env Pendulum-v1 --threshold -200 --episodes 8 --seeds 0 1 2 3 4 --out results/pendulum.jsonl
$PY scripts/check_targets.py --env MountainCarContinuous-v0 --threshold 90 --episodes 8 --seeds 0 1 2 3 4 --out results/mountaincar.jsonl
$PY scripts/check_targets.py --env MountainCarContinuous-v0 --threshold 90 --episodes 3 --seeds 0 1 2 3 4 --out results/mountaincar.jsonl --set 'reward="known"'
$PY scripts/check_targets.py --env MountainCarContinuous-v0 --threshold 90 --episodes 3 --seeds 0 1 2 3 4 --out results/mountaincar.jsonl --set belief_tracking=false belief_input=false
$PY scripts/check_targets.py --env MountainCarContinuous-v0 --threshold 90 --episodes 3 --seeds 0 1 2 3 4 --out results/mountaincar.jsonl --set 'reward="known"' belief_tracking=false belief_input=false
