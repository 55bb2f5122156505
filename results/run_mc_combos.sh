#!/usr/bin/env bash
# MountainCar, 3 episodes, seeds 0-4: the other three combinations of reward model and belief
# tracking beside the defaults (learned reward, tracking and input on: the first three
# episodes of mountaincar_reward_check.jsonl). 2 workers, 1 thread each. From a snapshot
# worktree:
#   git worktree add --detach /work/expN <commit> && cd /work/expN && \
#       PY=/work/main/.venv/bin/python bash results/run_mc_combos.sh
set -e
cd "$(dirname "$0")/.."
export OMP_NUM_THREADS=1 PYTHONWARNINGS=ignore PYTHONPATH="$PWD"
PY=${PY:-.venv/bin/python}
for set in "belief_tracking=false belief_input=false" 'reward="known"' \
    'reward="known" belief_tracking=false belief_input=false'; do
    # shellcheck disable=SC2086
    $PY scripts/check_targets.py --env MountainCarContinuous-v0 --threshold 90 --episodes 3 \
        --seeds 0 1 2 3 4 --set $set --out results/mountaincar_combos.jsonl
done
