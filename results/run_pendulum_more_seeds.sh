#!/usr/bin/env bash
# Pendulum default (float64) on five more seeds, appended to results/pendulum_f64.jsonl, to see
# the seed-to-seed spread behind the 4-of-5 targets. 2 workers, 1 torch thread each.
set -e
cd "$(dirname "$0")/.."
export OMP_NUM_THREADS=1 PYTHONWARNINGS=ignore
.venv/bin/python scripts/check_targets.py --env Pendulum-v1 --threshold -200 --episodes 8 --seeds 5 6 7 8 9 --out results/pendulum_f64.jsonl --set 'rollout_dtype="float64"'
