"""Seconds numba takes to compile the fused kernels (kernels.warm_up: both history dtypes, all
signatures the engine uses) into an empty cache, and to load them from that cache in a second
process:

    .venv/bin/python results/oneoff/kernel_compile_time.py
"""

import os
import subprocess
import sys
import tempfile

CHILD = (
    "import time; t0 = time.perf_counter(); from bayes_policy_search import kernels; "
    "kernels.warm_up(); print(f'{time.perf_counter() - t0:.2f}')"
)
with tempfile.TemporaryDirectory() as cache:
    env = dict(os.environ, NUMBA_CACHE_DIR=cache)
    for what in ("compile into an empty cache", "load from that cache"):
        out = subprocess.run([sys.executable, "-c", CHILD], env=env, capture_output=True, text=True)
        print(f"{what}: {out.stdout.strip()} s (import and warm_up)")
