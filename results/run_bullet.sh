#!/usr/bin/env bash
# First learning check of InvertedPendulumBulletEnv-v0 (thesis settings: H 150, P 7, shared
# multi-output dynamics, shaped reward = cos of the pole angle); 3 seeds, 5 episodes, 2 workers.
# The evaluation return is the shaped one (at most 1 per step, 1000 steps).
set -e
cd "$(dirname "$0")/.."
export OMP_NUM_THREADS=1 PYTHONWARNINGS=ignore PYTHONPATH="$PWD"
PY=${PY:-.venv/bin/python}
$PY scripts/check_targets.py --env InvertedPendulumBulletEnv-v0 --threshold 900 --episodes 5 \
    --seeds 0 1 2 --out results/invertedpendulum_bullet.jsonl
# the same with imagined particles ending where the real episode would; run on its own at
# 88ba835 (log in run_bullet_termination.log), after the first command had run at 9b2cd53
# (|theta| > 0.2)
$PY scripts/check_targets.py --env InvertedPendulumBulletEnv-v0 --threshold 900 --episodes 5 \
    --seeds 0 1 2 --set imagined_termination=true --out results/invertedpendulum_bullet_termination.jsonl
