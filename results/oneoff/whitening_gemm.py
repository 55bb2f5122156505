"""The whitening of the features, psi = L_0^-1 phi, for one Pendulum generation (thesis config:
16 x 30 = 480 particles, 35 steps; dynamics 3 groups x D = 50, reward 1 x 150): as the engine
does it (a batched GEMM against the precomputed L_0^-T) and as a triangular solve, float64,
one thread, quiet machine:

    OMP_NUM_THREADS=1 .venv/bin/python results/oneoff/whitening_gemm.py
"""

import statistics
import time

import torch

torch.set_num_threads(1)
H, B = 35, 480
total = {"GEMM (the engine)": 0.0, "triangular solve": 0.0}
for G, D in ((3, 50), (1, 150)):
    g = torch.Generator().manual_seed(0)
    A = torch.randn(G, D, D, generator=g, dtype=torch.float64)
    L = torch.linalg.cholesky(A @ A.mT + D * torch.eye(D, dtype=torch.float64))
    eye = torch.eye(D, dtype=torch.float64).expand(G, D, D)
    whiten_t = torch.linalg.solve_triangular(L, eye, upper=False).mT.contiguous()
    phi = torch.randn(G, B, D, generator=g, dtype=torch.float64)
    ways = {
        "GEMM (the engine)": lambda: phi @ whiten_t,
        "triangular solve": lambda: torch.linalg.solve_triangular(L.mT, phi, upper=True, left=False),
    }
    assert torch.allclose(ways["GEMM (the engine)"](), ways["triangular solve"](), atol=1e-12)
    for name, f in ways.items():
        for _ in range(5):
            f()
        ts = []
        for _ in range(51):
            t0 = time.perf_counter()
            f()
            ts.append(time.perf_counter() - t0)
        us = 1e6 * statistics.median(ts)
        total[name] += H * us / 1e3
        print(f"{G} x ({B} x {D}) x ({D} x {D}), {name}: {us:.0f} us per step")
for name, ms in total.items():
    print(f"{name}: {ms:.1f} ms per generation (both models, {H} steps)")
