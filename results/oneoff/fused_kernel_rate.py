"""How fast the fused history kernel (bayes_policy_search/kernels.py) runs, and three variants.

On the Pendulum thesis shapes (dynamics: 3 groups x 480 particles x D = 50; reward: 1 x 480 x
150; H = 35), with random rows in a hot buffer: ms per generation (the kernel summed over steps
t = 0..34), GB/s of history rows read, ns per row, for float64 and float32 histories. Beside it,
three variants written here only (not in the library): two passes per particle (all dot
products first), four rows at a time, and the row-at-a-time kernel without the probes. Run on a
quiet machine, one thread:

    OMP_NUM_THREADS=1 .venv/bin/python results/oneoff/fused_kernel_rate.py
"""

import time

import numba
import numpy as np

from bayes_policy_search import kernels

jit = numba.njit(fastmath={"reassoc", "contract", "nsz"}, boundscheck=False)


@jit
def two_pass(hist, dinv2, zeta, t, psi, mean, quad, g):
    N, H, D = hist.shape
    M = zeta.shape[2]
    gs = np.empty(D)
    kk = np.empty(H)
    for n in range(N):
        p = psi[n]
        h = hist[n]
        for j in range(t):
            k = 0.0
            for d in range(D):
                k += h[j, d] * p[d]
            kk[j] = k
        for d in range(D):
            gs[d] = p[d]
        q = 0.0
        for j in range(t):
            k = kk[j]
            a = k * dinv2[n, j]
            q += k * a
            for m in range(M):
                mean[n, m] += k * zeta[n, j, m]
            for d in range(D):
                gs[d] -= a * h[j, d]
        quad[n] = q
        for d in range(D):
            g[n, d] = gs[d]


@jit
def four_rows(hist, dinv2, zeta, t, psi, mean, quad, g):
    N, H, D = hist.shape
    M = zeta.shape[2]
    gs = np.empty(D)
    for n in range(N):
        p = psi[n]
        h = hist[n]
        for d in range(D):
            gs[d] = p[d]
        q = 0.0
        j = 0
        while j < t:
            r = min(4, t - j)
            k0 = k1 = k2 = k3 = 0.0
            for d in range(D):
                k0 += h[j, d] * p[d]
                if r > 1:
                    k1 += h[j + 1, d] * p[d]
                if r > 2:
                    k2 += h[j + 2, d] * p[d]
                if r > 3:
                    k3 += h[j + 3, d] * p[d]
            ks = (k0, k1, k2, k3)
            for i in range(r):
                a = ks[i] * dinv2[n, j + i]
                q += ks[i] * a
                for m in range(M):
                    mean[n, m] += ks[i] * zeta[n, j + i, m]
                for d in range(D):
                    gs[d] -= a * h[j + i, d]
            j += r
        quad[n] = q
        for d in range(D):
            g[n, d] = gs[d]


def per_generation(fn, H=35):
    total = 0.0
    for t in range(H):
        ts = []
        for _ in range(5):
            t0 = time.perf_counter()
            fn(t)
            ts.append(time.perf_counter() - t0)
        total += float(np.median(ts))
    return total


rng = np.random.default_rng(0)
print("| history dtype | model | variant | ms / generation | GB/s of rows | ns / row |")
print("|---|---|---|---|---|---|")
for dt in (np.float64, np.float32):
    for name, G, D in (("dynamics 3 x 50", 3, 50), ("reward 1 x 150", 1, 150)):
        B, H, M = 480, 35, 1
        N = G * B
        hist = (rng.standard_normal((N, H, D)) * 0.1).astype(dt)
        dinv2 = rng.random((N, H)).astype(dt)
        zeta = rng.standard_normal((N, H, M))
        psi = rng.standard_normal((N, D))
        mean, quad, g = np.zeros((N, M)), np.zeros(N), np.empty((N, D), dt)
        probes, pg = rng.standard_normal((G, 6, D)), np.empty((N, 6))
        no_probes, no_pg = np.empty((G, 0, D)), np.empty((N, 0))
        variants = {
            "library kernel (with probes)": lambda t: kernels.history_step(
                hist, dinv2, zeta, t, psi, mean, quad, g, probes, pg, B
            ),
            "library kernel, no probes": lambda t: kernels.history_step(
                hist, dinv2, zeta, t, psi, mean, quad, g, no_probes, no_pg, B
            ),
            "two passes": lambda t: two_pass(hist, dinv2, zeta, t, psi, mean, quad, g),
            "four rows at a time": lambda t: four_rows(hist, dinv2, zeta, t, psi, mean, quad, g),
        }
        rows = N * H * (H - 1) // 2
        for vname, fn in variants.items():
            fn(3)  # compile
            sec = per_generation(fn)
            gbs = rows * D * hist.itemsize / sec / 1e9
            print(
                f"| {dt.__name__} | {name} | {vname} | {1e3 * sec:.1f} | {gbs:.1f} | "
                f"{1e9 * sec / rows:.0f} |"
            )
