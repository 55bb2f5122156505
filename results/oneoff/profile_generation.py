"""torch.profiler over three Pendulum generations (thesis config, fitted to one random
episode, one thread), ops grouped by input shape: which torch ops a generation spends its
time in, with the fused history kernel (numba's time is not an aten op and does not show) or
with torch ops (argument "torch"). It also runs on commits before the fused kernel existed
(53a18a3: zero-filled history buffers allocated every generation), from a worktree of them:

    OMP_NUM_THREADS=1 PYTHONPATH=. .venv/bin/python results/oneoff/profile_generation.py [fused|torch]
"""

import inspect
import sys

import torch
from torch.profiler import profile

from agents.bps import BayesPolicySearchAgent
from bayes_policy_search.config import thesis_config

from bayes_policy_search.rollout import RolloutEngine

# before the fused kernel (53a18a3) the engine has no kernel argument; its package has no
# kernels module either (an editable install would hand over the current one: not imported)
has_kernel = "kernel" in inspect.signature(RolloutEngine.__init__).parameters
if has_kernel:
    from bayes_policy_search import kernels

    kernels.warm_up()

torch.set_num_threads(1)
cfg = thesis_config("Pendulum-v1", episodes=1, eval_episodes=0)
agent = BayesPolicySearchAgent("Pendulum-v1", cfg, seed=0).learn()
agent.fit_models()
eng = agent.rollout_engine()
if has_kernel:
    eng.kernel = sys.argv[1] if len(sys.argv) > 1 else "fused"
gen = torch.Generator().manual_seed(1)
th = torch.randn(16, agent.policy.num_params, generator=gen, dtype=torch.float64)
s0 = agent.sample_start_states(30)
nz = eng.draw_noise(30, gen)
eng.evaluate(th, s0, nz)
with profile(record_shapes=True) as prof:
    for _ in range(3):
        eng.evaluate(th, s0, nz)
print(f"kernel={eng.kernel if has_kernel else 'torch ops (before the fused kernel)'}, 3 generations")
print(prof.key_averages(group_by_input_shape=True).table(sort_by="self_cpu_time_total", row_limit=15))
