"""One-off diagnosis: where do MountainCar's imagined returns come from once the reward
hyperparameters are LML-fitted (reward_prior_check, the default)?

After each policy search, the chosen policy is rolled out in imagination (the agent's engine,
100 particles from reset start states, H = 120) and its discounted imagined reward is split
by where the particle is when it earns it: past the goal (x >= 0.45, states real episodes
never record, because they end there) or not. The one-off's own start-state draws use the
agent's generator, so its episodes after the first policy search differ from those of the
check_targets.py run of the same seed.

    OMP_NUM_THREADS=1 .venv/bin/python results/oneoff/mountaincar_imagined_sources.py SEED EPISODES \
        [KEY=JSON ...]   # config overrides, e.g. reward_features=150
"""

import json
import sys

import torch

from agents import BayesPolicySearchAgent
from bayes_policy_search.config import thesis_config
from bayes_policy_search.evaluation import evaluate

seed, episodes = int(sys.argv[1]), int(sys.argv[2])
overrides = {k: json.loads(v) for k, v in (a.split("=", 1) for a in sys.argv[3:])}
torch.set_num_threads(1)
env_id = "MountainCarContinuous-v0"
agent = BayesPolicySearchAgent(env_id, thesis_config(env_id, episodes=episodes, **overrides), seed=seed)
agent.learn(agent.config.random_episodes)
while agent.num_episodes < episodes:
    agent.learn(agent.num_episodes + 1)
    eng = agent.rollout_engine()
    P = 100
    g = torch.Generator().manual_seed(11)
    s0 = agent.sample_start_states(P)
    theta = agent.policy.get_flat().detach().unsqueeze(0)
    res = eng.evaluate(theta, s0, eng.draw_noise(P, g), record=True)
    x = res.states[0, :, :-1, 0]  # (P, H): the state each reward is earned from
    disc = torch.tensor(eng.discounts, dtype=torch.float64)
    r = res.rewards[0] * disc
    past = x >= 0.45
    real = evaluate(agent, agent.env, episodes=5).mean
    print(
        f"after episode {agent.num_episodes}: reward prior rejected "
        f"{agent._reward_prior_rejected} | real eval (5) {real:6.1f} | imagined "
        f"{float(res.returns[0]):9.1f} = past the goal {float(r[past].sum() / P):9.1f} + before "
        f"it {float(r[~past].sum() / P):8.1f} | particles past the goal "
        f"{float(past.any(1).double().mean()):.2f}, steps there {float(past.double().mean()):.2f}"
        f" | reward/step past the goal mean {float(res.rewards[0][past].mean()) if past.any() else float('nan'):8.1f}"
        f" max {float(res.rewards[0][past].max()) if past.any() else float('nan'):8.1f}"
    )
