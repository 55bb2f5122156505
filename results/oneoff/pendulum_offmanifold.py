"""One-off diagnosis: where do imagined Pendulum rollouts earn their (impossible) positive
rewards? Trains seed SEED for EPISODES episodes (default config), then records imagined
rollouts of the chosen policy from reset starts and reports |(cos, sin)| of imagined states and
the learned reward against the true reward at those states.

    OMP_NUM_THREADS=1 .venv/bin/python results/oneoff/pendulum_offmanifold.py 6 3
"""

import sys

import torch

from agents import BayesPolicySearchAgent
from bayes_policy_search.config import thesis_config
from bayes_policy_search.envs import get_env_spec

seed, episodes = int(sys.argv[1]), int(sys.argv[2])
torch.set_num_threads(1)
agent = BayesPolicySearchAgent(
    "Pendulum-v1", thesis_config("Pendulum-v1", episodes=episodes), seed=seed
)
agent.learn()
for h in agent.history:
    print(h["episode"], round(h["eval/mean_return"]), h.get("rollout/imagined_return_H"))
engine = agent.rollout_engine()
g = torch.Generator().manual_seed(0)
P = 200
s0 = agent.sample_start_states(P)
theta = agent.policy.get_flat().detach().unsqueeze(0)
res = engine.evaluate(theta, s0, engine.draw_noise(P, g), record=True)
S, A, R = res.states[0], res.actions[0], res.rewards[0]  # (P, H+1, 3), (P, H, 1), (P, H)
norm = S[:, 1:, :2].norm(dim=-1)
true_r = get_env_spec("Pendulum-v1").reward_fn(
    S[:, :-1].reshape(-1, 3), A.reshape(-1, 1), S[:, 1:].reshape(-1, 3)
).reshape(P, -1)
print("imagined return mean", float(res.returns[0]))
print("|(cos,sin)| quantiles 0/5/50/95/100%:",
      torch.quantile(norm.flatten(), torch.tensor([0, .05, .5, .95, 1.], dtype=norm.dtype)))
print("imagined reward  quantiles:",
      torch.quantile(R.flatten(), torch.tensor([0, .05, .5, .95, 1.], dtype=R.dtype)))
print("true reward at imagined states quantiles:",
      torch.quantile(true_r.flatten(), torch.tensor([0, .05, .5, .95, 1.], dtype=R.dtype)))
pos = R > 0
print("fraction of imagined rewards > 0:", float(pos.double().mean()))
if pos.any():
    print("  |(cos,sin)| where r > 0: median", float(norm[pos].median()),
          " elsewhere", float(norm[~pos].median()))
    print("  |thetadot| where r > 0: median", float(S[:, 1:, 2][pos].abs().median()))

# the fitted (untracked) reward model where the imagined rewards were largest
rm = agent.reward_model
f = rm.features
print("reward lengthscales", f.lengthscale.detach().flatten().tolist() if hasattr(f, "lengthscale") else None)
print("reward signal_std", f.log_signal_std.exp().tolist(), "noise_var", rm.noise_var.tolist(),
      "prior_var", rm.prior_var.tolist(), "y_std", rm.y_std.tolist(), "x_std", rm.x_std.tolist())
top = R.flatten().argsort(descending=True)[:5]
x = torch.cat([S[:, :-1].reshape(-1, 3), A.reshape(-1, 1)], -1)[top]
m, v = rm.predict(x)
print("top imagined states (cos, sin, thetadot, a):", x.tolist())
print("fitted reward mean there", m.flatten().tolist(), "std", v.sqrt().flatten().tolist())
d = agent._dataset()
print("data thetadot range", float(d[0][:, 2].min()), float(d[0][:, 2].max()))
