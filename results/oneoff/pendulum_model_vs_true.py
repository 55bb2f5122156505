"""Pendulum-v1, after the random episode: does the learned model mis-rank policies, or does
CMA-ES fail to find the good ones under it?

Known reward, belief off (the cleanest agent). For each seed: fit the dynamics on the random
episode, then (a) the agent's own CMA-ES search under the model (60 generations, as
``_epoch``) and (b) the same search on the TRUE dynamics (results/oneoff/
pendulum_true_model_horizon.py), same policy object and input normalisation. Both policies
are scored under the model (H = 35, 1000 reset starts, one noise draw) and for real (true
dynamics, H = 35 and the 200-step episode, 1000 reset starts).

    OMP_NUM_THREADS=1 PYTHONPATH=. .venv/bin/python results/oneoff/pendulum_model_vs_true.py
"""

import sys

import numpy as np
import torch

from agents import BayesPolicySearchAgent
from bayes_policy_search.config import thesis_config
from bayes_policy_search.envs.rewards import pendulum_start_states
from bayes_policy_search.optim.cmaes import CMAESTrainer

sys.path.insert(0, "results/oneoff")
from pendulum_true_model_horizon import rollout  # noqa: E402

torch.set_num_threads(1)


def main(seeds):
    print("| seed | policy | model H=35 | true H=35 | true 200 steps |")
    print("|---|---|---|---|---|")
    for seed in seeds:
        cfg = thesis_config(
            "Pendulum-v1", reward="known", belief_tracking=False, belief_input=False
        )
        agent = BayesPolicySearchAgent("Pendulum-v1", cfg, seed=seed)
        agent.learn(1)
        agent.fit_models()
        engine = agent.rollout_engine()
        x0 = agent.policy.get_flat().numpy()

        def model_fitness(thetas):
            s0 = agent.sample_start_states(cfg.particles)
            noise = engine.draw_noise(cfg.particles, agent.rollout_generator)
            return engine.evaluate(thetas, s0, noise).returns.to(torch.float64)

        g = torch.Generator().manual_seed(seed)

        def true_fitness(thetas):
            return rollout(agent.policy, thetas, pendulum_start_states(cfg.particles, g), 35, 0.995)

        th_model = CMAESTrainer(cfg.cmaes, seed).optimize(model_fitness, x0).theta
        th_true = CMAESTrainer(cfg.cmaes, seed).optimize(true_fitness, x0).theta
        thetas = torch.from_numpy(np.stack([th_model, th_true]))
        ge = torch.Generator().manual_seed(999)
        s_eval = pendulum_start_states(1000, ge)
        m = engine.evaluate(thetas, s_eval, engine.draw_noise(1000, ge)).returns
        t35 = rollout(agent.policy, thetas, s_eval, 35, 0.995)
        t200 = rollout(agent.policy, thetas, s_eval, 200, 1.0)
        for i, name in enumerate(["searched on model", "searched on truth"]):
            print(f"| {seed} | {name} | {m[i]:.1f} | {t35[i]:.1f} | {t200[i]:.0f} |", flush=True)


if __name__ == "__main__":
    main([int(s) for s in sys.argv[1:]] or range(5))
