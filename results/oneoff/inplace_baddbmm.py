# One-off microbenchmark (BENCHMARKS.md): baddbmm_ into a strided history row vs out of place.
# Run: .venv/bin/python results/oneoff/inplace_baddbmm.py
import torch, time, statistics
torch.set_num_threads(1)
def tm(f, n=30):
    for _ in range(3): f()
    ts=[]
    for _ in range(n):
        t0=time.perf_counter(); f(); ts.append(time.perf_counter()-t0)
    return statistics.median(ts)*1e6
dt=torch.float32
G,B,H,D = 3,480,35,50
hist = torch.randn(G,B,H+1,D,dtype=dt)*0.1
cos = torch.randn(G,B,D,dtype=dt); W = torch.randn(G,D,D,dtype=dt)
t=17
row = hist[:, :, t]
print("matmul out=row", round(tm(lambda: torch.matmul(cos, W, out=row))), "matmul+copy", round(tm(lambda: row.copy_(cos @ W))))
print("k ext bmm", round(tm(lambda: hist[:, :, t:t+1] @ hist[:, :, :t+1].mT)))
psi = torch.randn(G,B,D,dtype=dt)
print("k plain bmm", round(tm(lambda: psi.unsqueeze(-2) @ hist[:, :, :t].mT)))
a = torch.randn(G*B,1,t,dtype=dt)
r3 = hist[:, :, t].reshape(G*B,1,D)
print("baddbmm_ strided", round(tm(lambda: r3.baddbmm_(a, hist[:, :, :t].reshape(G*B,t,D), alpha=-1.0))))
print("bmm back + sub", round(tm(lambda: psi - (a.view(G,B,1,t) @ hist[:, :, :t]).squeeze(-2))))
print("baddbmm contiguous input", round(tm(lambda: torch.baddbmm(psi.reshape(G*B,1,D), a, hist[:, :, :t].reshape(G*B,t,D), alpha=-1.0))))
