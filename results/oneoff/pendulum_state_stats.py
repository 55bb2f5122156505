"""How far the policy's input statistics move at the first refit after a solved episode.

Pendulum-v1, default agent, seed 0 (solves on its first policy episode): the state mean and
std of the random episode alone, then of both episodes (what the second fit normalises with),
and the mean's shift in units of the old std.

    OMP_NUM_THREADS=1 PYTHONPATH=. .venv/bin/python results/oneoff/pendulum_state_stats.py
"""

import numpy as np
import torch

from agents import BayesPolicySearchAgent
from bayes_policy_search.config import thesis_config

torch.set_num_threads(1)
agent = BayesPolicySearchAgent("Pendulum-v1", thesis_config("Pendulum-v1", eval_episodes=0), seed=0)
agent.learn(2)
print("episode returns:", [round(h["return"]) for h in agent.history])
one = agent.data["obs"][0]
both = np.concatenate(agent.data["obs"][:2])
m1, s1 = one.mean(0), one.std(0, ddof=1)
m2, s2 = both.mean(0), both.std(0, ddof=1)
for name, v in [("mean, random episode", m1), ("std, random episode", s1),
                ("mean, both episodes", m2), ("std, both episodes", s2),
                ("mean shift / old std", (m2 - m1) / s1), ("std ratio new / old", s2 / s1)]:
    print(f"{name:24s} cos, sin, thdot = " + ", ".join(f"{x:+.3f}" for x in v))
