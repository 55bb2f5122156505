# One-off microbenchmark (BENCHMARKS.md): the history step eager vs torch.compile.
# Run: .venv/bin/python results/oneoff/compile_history_step.py
import torch, time, statistics
torch.set_num_threads(1)
f64, f32 = torch.float64, torch.float32
def tm(f, n=20):
    f(); f(); ts=[]
    for _ in range(n):
        t0=time.perf_counter(); f(); ts.append(time.perf_counter()-t0)
    return statistics.median(ts)*1e6
def step(psi, mean0, U, V, nv, eps, t: int):
    # U-form: c = U psi, g = psi - U^T c, quad = psi.g, mean = mean0 + c.V ; then write
    Ut = U[:, :, :t]
    c = (Ut * psi.unsqueeze(-2)).sum(-1)              # (G,B,t)
    g = psi - (c.unsqueeze(-1) * Ut).sum(-2)          # (G,B,D)
    c64 = c.to(f64)
    quad = ((psi * g).sum(-1)).to(f64).clamp_min(0)
    mean = mean0 + (c64.unsqueeze(-1) * V[:, :, :t]).sum(-2)
    d = torch.sqrt(1 + quad).unsqueeze(-1)
    y = mean + torch.sqrt(nv[:, None, None]) * d * eps
    U[:, :, t] = g / d.to(g.dtype)
    V[:, :, t] = (y - mean) / d
    return y
B, H = 480, 35
for G, D in ((3, 50), (1, 150)):
    U = torch.zeros(G, B, H, D, dtype=f32); V = torch.zeros(G, B, H, 1, dtype=f64)
    U[:, :, :20] = torch.randn(G, B, 20, D) * 0.1; V[:, :, :20] = torch.randn(G,B,20,1, dtype=f64)
    psi = torch.randn(G, B, D, dtype=f32); mean0 = torch.randn(G, B, 1, dtype=f64)
    nv = torch.ones(G, dtype=f64); eps = torch.randn(G, B, 1, dtype=f64)
    t = 17
    print(G, D, "eager", round(tm(lambda: step(psi, mean0, U, V, nv, eps, t))))
    t0 = time.perf_counter()
    cs = torch.compile(step, dynamic=True)
    cs(psi, mean0, U, V, nv, eps, 16)
    print("compile s", round(time.perf_counter() - t0, 1))
    print(G, D, "compiled t=17", round(tm(lambda: cs(psi, mean0, U, V, nv, eps, 17))), "t=5", round(tm(lambda: cs(psi, mean0, U, V, nv, eps, 5))), "t=34", round(tm(lambda: cs(psi, mean0, U, V, nv, eps, 34))))
    Uc = U.clone(); Vc = V.clone()
    y1 = step(psi, mean0, U, V, nv, eps, 18); y2 = cs(psi, mean0, Uc, Vc, nv, eps, 18)
    print("diff", float((y1-y2).abs().max()), float((U-Uc).abs().max()))
