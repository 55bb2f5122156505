#!/usr/bin/env bash
# Pendulum: thesis settings with the float32-history engine, start states as in Algorithm 2
# (visited_starts 0) and with half drawn from the states of the policy's own real episodes
# (visited_starts 0.5). 2 workers, 1 torch thread each.
set -e
cd "$(dirname "$0")/.."
export OMP_NUM_THREADS=1 PYTHONWARNINGS=ignore
.venv/bin/python scripts/check_targets.py --env Pendulum-v1 --threshold -200 --episodes 8 --seeds 0 1 2 3 4 --out results/pendulum_visited_policy.jsonl --set visited_starts=0.5
.venv/bin/python scripts/check_targets.py --env Pendulum-v1 --threshold -200 --episodes 8 --seeds 0 1 2 3 4 --out results/pendulum_f32.jsonl
