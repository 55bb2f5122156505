#!/usr/bin/env bash
# The evaluation-harness timing and the quickstart wall clock in BENCHMARKS.md (quiet machine).
set -e
cd "$(dirname "$0")/.."
export PYTHONWARNINGS=ignore
PY=.venv/bin/python
OUT=results/bench
mkdir -p $OUT
$PY scripts/bench.py evaluation --threads 1 --repeats 5 > $OUT/evaluation.md
rm -rf /tmp/bps_quickstart
/usr/bin/time -f "%e s wall" -o $OUT/quickstart_time.txt $PY scripts/train.py --env Pendulum-v1 --logdir /tmp/bps_quickstart > $OUT/quickstart.log 2>&1
