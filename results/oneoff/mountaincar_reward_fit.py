"""One-off diagnosis: can the learned reward model represent MountainCar's goal at all?

After a run's first episodes (defaults: the hand-set reward prior), compare the reward
model's predictions at the goal transitions (r ~ +100) and at the steps just before them
(r ~ -0.1 a^2), for the hand-set hyperparameters and for an LML fit (with the soft bounds,
targets standardised) on the same data, at 50 and 150 features.

    OMP_NUM_THREADS=1 .venv/bin/python results/oneoff/mountaincar_reward_fit.py SEED EPISODES

"sf" is the features' signal amplitude in each model's own target units (raw for the hand-set
model, standardised for the LML fits); the means and sds are in raw reward units.
"""

import sys

import torch

from agents import BayesPolicySearchAgent
from bayes_policy_search.config import thesis_config
from bayes_policy_search.models.regressor import BLRRegressor

seed, episodes = int(sys.argv[1]), int(sys.argv[2])
torch.set_num_threads(1)
env_id = "MountainCarContinuous-v0"
# the hand-set prior throughout (it ran before reward_prior_check existed as a default): the
# first row is the hand-set model
config = thesis_config(env_id, episodes=episodes, reward_prior_check=None)
agent = BayesPolicySearchAgent(env_id, config, seed=seed)
agent.learn()
print("eval per episode:", [round(h["eval/mean_return"]) for h in agent.history])
obs, act, rew, nxt = agent._dataset()
x = torch.cat([obs, act], -1)
if agent.config.reward_inputs == "sas":  # the reward model's inputs
    x = torch.cat([x, nxt], -1)
goal = rew > 50
idx = goal.nonzero().squeeze(-1)
before = torch.cat([torch.arange(i - 5, i) for i in idx.tolist()])
far = (obs[:, 0] < 0.0).nonzero().squeeze(-1)
print(f"N = {len(rew)}, goal transitions {int(goal.sum())} (x = "
      f"{[round(float(v), 3) for v in obs[idx, 0]]}), reward std {float(rew.std()):.2f}")


def report(name, model):
    m, v = model.predict(x, include_noise=False)
    m, sd = m.squeeze(-1), v.squeeze(-1).sqrt()
    ls = model.features.log_lengthscale.exp().detach().flatten()
    sf = float(model.features.log_signal_std.exp().detach().flatten()[0])
    print(
        f"{name:28s} ls {[round(float(v), 3) for v in ls]} sf {sf:.3g} noise "
        f"{float(model.noise_var.sqrt()[0] * model.y_std[0]):.3g} (raw) | at goal mean "
        f"{float(m[idx].mean()):7.1f} sd {float(sd[idx].mean()):6.1f} | 5 steps before mean "
        f"{float(m[before].mean()):7.2f} (max {float(m[before].max()):6.1f}) | x < 0 mean "
        f"{float(m[far].mean()):6.2f} |m| max {float(m[far].abs().max()):6.1f} sd "
        f"{float(sd[far].mean()):6.1f}"
    )


report("agent's (hand-set, D=50)", agent.reward_model)
for D in (50, 150, 400):
    mdl = BLRRegressor(x.shape[1], 1, D, seed=seed + 1)
    mdl.fit(x, rew.unsqueeze(-1), iterations=100)
    report(f"LML fit, D={D}", mdl)
