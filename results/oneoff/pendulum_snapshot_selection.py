"""Pendulum-v1, first policy search (after the random episode), default agent: how different
are the real 200-step returns of the search's own snapshots, and does the model's 200-step
imagined return pick the good ones?

Candidates: the CMA-ES distribution mean after generations 10, 20, ..., 60 (60 is what the
agent runs now) and the best candidate evaluated. "model 200" is the imagined return over 200
steps (100 fresh reset starts, one noise draw, belief tracking as in the fitness); "real" the
harness's 10 evaluation episodes. The last columns: what picking by "model 200" gets.

    OMP_NUM_THREADS=1 PYTHONPATH=. .venv/bin/python results/oneoff/pendulum_snapshot_selection.py 0 1 2
"""

import sys

import gymnasium
import numpy as np
import torch

from agents import BayesPolicySearchAgent
from bayes_policy_search.config import thesis_config
from bayes_policy_search.evaluation import evaluate

torch.set_num_threads(1)


def main(seeds, extra=None):
    cfg = thesis_config("Pendulum-v1", **(extra or {}))
    envs = [gymnasium.make("Pendulum-v1") for _ in range(10)]
    names = [f"mean@{g}" for g in range(10, cfg.cmaes.generations + 1, 10)] + ["best"]
    print("| seed | " + " | ".join(names) + " | final mean | picked by model 200 |")
    print("|---|" + "---|" * (len(names) + 2))
    for seed in seeds:
        agent = BayesPolicySearchAgent("Pendulum-v1", cfg, seed=seed)
        agent.learn(1)
        agent.fit_models()
        engine = agent.rollout_engine()

        def fitness(thetas):
            s0 = agent.sample_start_states(cfg.particles)
            noise = engine.draw_noise(cfg.particles, agent.rollout_generator)
            return engine.evaluate(thetas, s0, noise).returns.to(torch.float64)

        res = agent.cmaes.optimize(fitness, agent.policy.get_flat().numpy())
        cands = [res.means[g - 1] for g in range(10, cfg.cmaes.generations + 1, 10)]
        cands.append(res.best_theta)
        thetas = torch.from_numpy(np.stack(cands))
        judge = agent.rollout_engine(200)
        s0 = agent.sample_start_states(100)
        model = judge.evaluate(thetas, s0, judge.draw_noise(100, agent.rollout_generator)).returns
        real = []
        for th in cands:
            agent.policy.set_flat(torch.from_numpy(th))
            real.append(evaluate(agent, envs[0], episodes=10, envs=envs).mean)
        pick = int(torch.argmax(model))
        cells = " | ".join(f"{m:.0f} / {r:.0f}" for m, r in zip(model.tolist(), real))
        print(f"| {seed} | {cells} | {real[-2]:.0f} | {real[pick]:.0f} |", flush=True)


if __name__ == "__main__":
    main([int(s) for s in sys.argv[1:]] or range(10))
