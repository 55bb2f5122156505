#!/usr/bin/env bash
# First learning check of InvertedDoublePendulumBulletEnv-v0 (thesis settings: H 150, P 7,
# shared multi-output dynamics, learned reward on (s, a); no known termination function, so
# imagined particles never end); 3 seeds, 5 episodes, 2 workers. The threshold only labels the
# table (no target in the issues); the env's return is at most about 9.4 per step, 1000 steps.
# From a snapshot worktree:
#   git worktree add --detach /work/expN <commit> && cd /work/expN && bash results/run_bullet_double.sh
set -e
cd "$(dirname "$0")/.."
export OMP_NUM_THREADS=1 PYTHONWARNINGS=ignore PYTHONPATH="$PWD"
PY=${PY:-.venv/bin/python}
$PY scripts/check_targets.py --env InvertedDoublePendulumBulletEnv-v0 --threshold 9000 \
    --episodes 5 --seeds 0 1 2 --out results/inverteddoublependulum_bullet.jsonl
# the same with imagined particles ending where the real episode would (terminal_fn added after
# the first command had run at 1d9e844)
$PY scripts/check_targets.py --env InvertedDoublePendulumBulletEnv-v0 --threshold 9000 \
    --episodes 5 --seeds 0 1 2 --set imagined_termination=true \
    --out results/inverteddoublependulum_bullet_termination.jsonl
# the defaults (imagined termination) for 10 episodes, seeds 0 and 2, at 8aebca1
$PY scripts/check_targets.py --env InvertedDoublePendulumBulletEnv-v0 --threshold 9000 \
    --episodes 10 --seeds 0 2 --out results/inverteddoublependulum_bullet_10ep.jsonl
