"""One-off diagnosis: at each epoch of a MountainCar run (defaults), what do the incumbent
check's imagined rollouts of the previous and the new policy look like, against their real
evaluation returns?

    OMP_NUM_THREADS=1 .venv/bin/python results/oneoff/mountaincar_incumbent_diag.py SEED EPISODES
"""

import sys

import numpy as np
import torch

from agents import BayesPolicySearchAgent
from bayes_policy_search.config import thesis_config
from bayes_policy_search.evaluation import evaluate

seed, episodes = int(sys.argv[1]), int(sys.argv[2])
torch.set_num_threads(1)
env_id = "MountainCarContinuous-v0"
agent = BayesPolicySearchAgent(env_id, thesis_config(env_id, episodes=episodes), seed=seed)
orig = agent.incumbent_check


def check(incumbent, candidate, engine=None):
    chosen, scalars = orig(incumbent, candidate, engine)
    # the same kind of draws again, recorded, to see where the particles go
    c = agent.config
    eng = agent.rollout_engine(c.incumbent_horizon or c.horizon)
    g = torch.Generator().manual_seed(7)
    P = c.eval_particles
    s0 = agent.sample_start_states(P)
    res = eng.evaluate(torch.stack([incumbent, candidate]), s0, eng.draw_noise(P, g), record=True)
    saved = agent.policy.get_flat().detach().clone()
    real = []
    for th in (incumbent, candidate):
        agent.policy.set_flat(th)
        real.append(evaluate(agent, agent.env, episodes=5).mean)
    agent.policy.set_flat(saved)
    for name, i in (("incumbent", 0), ("candidate", 1)):
        pos = res.states[i, :, 1:, 0]  # (P, H)
        r = res.rewards[i]
        at_goal = pos >= 0.45
        print(
            f"  ep {agent.num_episodes + 1} {name}: real eval (5) {real[i]:7.1f} | imagined "
            f"{float(res.returns[i]):8.1f} | particles reaching x>=0.45 "
            f"{float(at_goal.any(1).double().mean()):.2f} | reward/step at goal "
            f"{float(r[at_goal].mean()) if at_goal.any() else float('nan'):7.1f}, elsewhere "
            f"{float(r[~at_goal].mean()):7.2f} (|r| max {float(r[~at_goal].abs().max()):7.1f}) "
            f"| per-particle return sd {float(res.particle_returns[i].std()):7.1f}"
        )
    print(f"  kept incumbent: {scalars['cmaes/kept_incumbent']}")
    return chosen, scalars


agent.incumbent_check = check
agent.learn()
print([round(h["eval/mean_return"]) for h in agent.history])
