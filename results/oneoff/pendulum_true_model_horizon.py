"""Pendulum-v1 policy search on the TRUE dynamics and reward: does H = 35 suffice?

Isolates the objective (H-step discounted return from reset starts) and the optimiser
(CMA-ES, sigma0 2, popsize 16, 60 generations per epoch, warm start, P start states drawn
afresh each generation) from the learned models. Reports the 200-step return of the policy
after each "epoch" over 100 fixed reset states (same for every row).

    OMP_NUM_THREADS=1 PYTHONPATH=. .venv/bin/python results/oneoff/pendulum_true_model_horizon.py
"""

import math
import sys

import numpy as np
import torch

from bayes_policy_search.envs.rewards import pendulum_reward, pendulum_start_states
from bayes_policy_search.optim.cmaes import CMAESConfig, CMAESTrainer
from bayes_policy_search.policy import MLPPolicy

torch.set_num_threads(1)


def step(s, a):
    """gymnasium Pendulum-v1 dynamics on observations [cos, sin, thdot]."""
    th = torch.atan2(s[..., 1], s[..., 0])
    thdot = s[..., 2]
    u = a[..., 0].clamp(-2.0, 2.0)
    newthdot = (thdot + (3 * 10.0 / 2 * torch.sin(th) + 3.0 * u) * 0.05).clamp(-8.0, 8.0)
    newth = th + newthdot * 0.05
    return torch.stack([torch.cos(newth), torch.sin(newth), newthdot], -1)


def rollout(policy, thetas, s0, H, gamma, tail=0):
    """Mean discounted H-step return; ``tail`` > 0 adds the last reward as if it were earned
    for ``tail`` more steps (a terminal value, not in the thesis)."""
    C, P = thetas.shape[0], s0.shape[0]
    s = s0.expand(C, P, 3)
    ret = torch.zeros(C, dtype=torch.float64)
    for t in range(H):
        a = policy.population_forward(thetas, s)
        s2 = step(s, a)
        r = pendulum_reward(s, a, s2).mean(-1)
        ret += gamma**t * r
        s = s2
    if tail:
        r_last = pendulum_reward(s, policy.population_forward(thetas, s), s).mean(-1)
        ret += gamma**H * r_last * (1 - gamma**tail) / (1 - gamma)
    return ret


def main(horizons, seeds, epochs=3, P=30, generations=60, tail=0):
    g_eval = torch.Generator().manual_seed(12345)
    s_eval = pendulum_start_states(100, g_eval)
    print("| H | seed | " + " | ".join(f"after epoch {e + 1}" for e in range(epochs)) + " |")
    print("|---|---|" + "---|" * epochs)
    summary = {}
    for H in horizons:
        for seed in seeds:
            g = torch.Generator().manual_seed(seed)
            policy = MLPPolicy(3, 1, -2.0, 2.0, belief_dim=0, hidden=(8,), generator=g)
            policy.set_input_normalization(torch.zeros(3), torch.tensor([0.7, 0.7, 3.0]))
            trainer = CMAESTrainer(CMAESConfig(generations=generations), seed=seed)
            theta = policy.get_flat().numpy()
            row = []
            for _ in range(epochs):

                def fitness(thetas):
                    s0 = pendulum_start_states(P, g)
                    return rollout(policy, thetas, s0, H, 0.995, tail)

                theta = trainer.optimize(fitness, theta).theta
                real = rollout(policy, torch.from_numpy(theta)[None], s_eval, 200, 1.0).item()
                row.append(real)
            summary.setdefault(H, []).append(row)
            print(f"| {H} | {seed} | " + " | ".join(f"{r:.0f}" for r in row) + " |", flush=True)
    print("\n| H | seeds >= -200 after epoch 1 / 2 / 3 | median after epoch 3 |")
    print("|---|---|---|")
    for H, rows in summary.items():
        rows = np.array(rows)
        ok = " / ".join(str(int((rows[:, e] >= -200).sum())) for e in range(rows.shape[1]))
        print(f"| {H} | {ok} of {len(rows)} | {np.median(rows[:, -1]):.0f} |")


if __name__ == "__main__":
    hs = [int(h) for h in sys.argv[1].split(",")] if len(sys.argv) > 1 else [35, 50, 70, 100]
    tail = int(sys.argv[2]) if len(sys.argv) > 2 else 0
    main(hs, seeds=range(10), tail=tail)
