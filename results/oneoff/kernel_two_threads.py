"""The fused history kernel split over two Python threads (it releases the GIL) against one
call, inside a real Pendulum generation (thesis config, fitted to one random episode): does a
second thread help the kernel? Quiet machine, torch on one thread:

    OMP_NUM_THREADS=1 .venv/bin/python results/oneoff/kernel_two_threads.py
"""

import statistics
import time
from concurrent.futures import ThreadPoolExecutor

import torch

import bayes_policy_search.kernels as K
from agents.bps import BayesPolicySearchAgent
from bayes_policy_search.config import thesis_config

torch.set_num_threads(1)
K.warm_up()
cfg = thesis_config("Pendulum-v1", episodes=1, eval_episodes=0)
agent = BayesPolicySearchAgent("Pendulum-v1", cfg, seed=0).learn()
agent.fit_models()
eng = agent.rollout_engine()
eng.kernel = "fused"
gen = torch.Generator().manual_seed(1)
th = torch.randn(16, agent.policy.num_params, generator=gen, dtype=torch.float64)
s0 = agent.sample_start_states(30)
nz = eng.draw_noise(30, gen)
one_call = K.history_step
pool = ThreadPoolExecutor(2)
spent = [0.0]


def split(*a):
    t0 = time.perf_counter()
    hist, dinv2, zeta, t, psi, mean, quad, g, probes, pg, batch = a
    N = hist.shape[0]
    groups = N // batch
    # the kernel's group index is n // batch: cut at a group boundary (or inside the only group)
    cut = (groups // 2) * batch if groups > 1 else N // 2
    parts = [(0, cut), (cut, N)]
    futs = []
    for lo, hi in parts:
        pr = probes[lo // batch : (hi - 1) // batch + 1]
        futs.append(
            pool.submit(
                one_call, hist[lo:hi], dinv2[lo:hi], zeta[lo:hi], t, psi[lo:hi], mean[lo:hi],
                quad[lo:hi], g[lo:hi], pr, pg[lo:hi], batch,
            )
        )  # fmt: skip
    out = max(f.result() for f in futs)
    spent[0] += time.perf_counter() - t0
    return out


def plain(*a):
    t0 = time.perf_counter()
    out = one_call(*a)
    spent[0] += time.perf_counter() - t0
    return out


ref = eng.evaluate(th, s0, nz).returns
for name, fn in (("one call", plain), ("two threads", split)) * 2:
    K.history_step = fn
    eng.evaluate(th, s0, nz)
    spent[0] = 0.0
    ts = []
    for _ in range(7):
        t0 = time.perf_counter()
        r = eng.evaluate(th, s0, nz).returns
        ts.append(time.perf_counter() - t0)
    print(
        f"{name}: {1e3 * statistics.median(ts):.0f} ms / generation, kernel {1e3 * spent[0] / 7:.0f}"
        f" ms, max |fitness diff| {float((r - ref).abs().max()):.1e}"
    )
