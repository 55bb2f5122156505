#!/usr/bin/env bash
# Every timing in BENCHMARKS.md (quiet machine unless a line says "busy"). Outputs in results/bench/.
set -e
cd "$(dirname "$0")/.."
export PYTHONWARNINGS=ignore
PY=.venv/bin/python
OUT=results/bench
mkdir -p $OUT
bench_eval() {  # evaluation harness and the quickstart wall clock (was results/run_bench_eval.sh)
  $PY scripts/bench.py evaluation --threads 1 --repeats 5 > $OUT/evaluation.md
  rm -rf /tmp/bps_quickstart
  /usr/bin/time -f "%e s wall" -o $OUT/quickstart_time.txt $PY scripts/train.py --env Pendulum-v1 --logdir /tmp/bps_quickstart > $OUT/quickstart.log 2>&1
}
# `bash results/run_bench.sh eval` runs only bench_eval
if [ "${1:-all}" = eval ]; then bench_eval; exit 0; fi
$PY scripts/bench.py generation --threads 1 --repeats 7 > $OUT/generation_1thread.md
$PY scripts/bench.py generation --threads 2 --repeats 7 --envs Pendulum-v1 --reference-candidates 1 > $OUT/generation_2threads.md
# one busy single-threaded neighbour on the other core
$PY -c "while True: pass" & BUSY=$!
$PY scripts/bench.py generation --threads 1 --repeats 5 --envs Pendulum-v1 --reference-candidates 1 > $OUT/generation_1thread_busy.md
$PY scripts/bench.py generation --threads 2 --repeats 5 --envs Pendulum-v1 --reference-candidates 1 > $OUT/generation_2threads_busy.md
kill $BUSY
$PY scripts/bench.py breakdown --threads 1 --repeats 5 > $OUT/breakdown.md
$PY scripts/bench.py memory > $OUT/memory.md
$PY scripts/bench.py scaling --threads 1 --repeats 3 > $OUT/scaling.md
bench_eval
