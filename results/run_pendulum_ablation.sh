#!/usr/bin/env bash
# Pendulum-v1 ablations of the default agent (seeds 0-4, 5 episodes: the reach target is
# "by episode 4"): known reward (learned dynamics), belief tracking and input off, both.
# 2 workers, 1 torch thread each. Run from a snapshot worktree of the commit under test:
#   git worktree add --detach /work/expN <commit> && cd /work/expN && bash results/run_pendulum_ablation.sh
set -e
cd "$(dirname "$0")/.."
export OMP_NUM_THREADS=1 PYTHONWARNINGS=ignore PYTHONPATH="$PWD"
PY=${PY:-.venv/bin/python}
OUT=results/pendulum_ablation.jsonl
$PY scripts/check_targets.py --env Pendulum-v1 --threshold -200 --episodes 5 --seeds 0 1 2 3 4 \
    --out $OUT --set 'reward="known"'
$PY scripts/check_targets.py --env Pendulum-v1 --threshold -200 --episodes 5 --seeds 0 1 2 3 4 \
    --out $OUT --set belief_tracking=false belief_input=false
$PY scripts/check_targets.py --env Pendulum-v1 --threshold -200 --episodes 5 --seeds 0 1 2 3 4 \
    --out $OUT --set 'reward="known"' belief_tracking=false belief_input=false
