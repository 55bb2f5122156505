"""What separates imagined from real returns? Diagnose a saved agent on evaluation starts.

    python scripts/diagnose.py runs/Pendulum-v1__bps__1__.../agent.pt --episodes 10

For each evaluation seed it reports the real return of the whole episode, the real return of
its first H steps, and the imagined returns (mean over particles) from the same start state of
the same policy under the fitted models, over H steps and over the whole episode length. If
the imagined whole-episode return is as bad as the real one, the policy is short-sighted (it
was optimised over H steps only); if it is good while the real one is bad, the model is wrong
where the policy goes; if imagined and real agree over H but the episode still fails, the
failure happens after the horizon.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from agents.bps import BayesPolicySearchAgent
from bayes_policy_search.evaluation import EVAL_SEED_OFFSET, run_episode


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("checkpoint")
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--particles", type=int, default=50)
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    agent = BayesPolicySearchAgent.load(args.checkpoint)
    c = agent.config
    engine_h = agent.world.rollout_engine(agent.policy, agent.config.horizon, agent.device)
    print(
        f"{agent.task.env_id}, after {agent.num_episodes} episodes, H={c.horizon}, gamma={c.gamma}"
    )
    print(
        "| eval seed | real return | real first-H (disc.) | imagined first-H (disc.) | "
        "imagined whole episode | real whole episode (disc.) |"
    )
    print("|---|---|---|---|---|---|")
    gen = torch.Generator().manual_seed(0)
    rows = []
    for i in range(args.episodes):
        seed = EVAL_SEED_OFFSET + i
        ep = run_episode(agent.env, agent, seed=seed, max_steps=c.max_episode_steps)
        T = ep.steps
        disc = c.gamma ** np.arange(T)
        s0 = torch.as_tensor(ep.observations[:1]).expand(args.particles, -1)
        theta = agent.policy.get_flat().detach().unsqueeze(0)
        im_h = float(
            engine_h.evaluate(theta, s0, engine_h.draw_noise(args.particles, gen)).returns[0]
        )
        engine_t = agent.world.rollout_engine(agent.policy, T, agent.device)
        im_t = float(
            engine_t.evaluate(theta, s0, engine_t.draw_noise(args.particles, gen)).returns[0]
        )
        H = min(c.horizon, T)
        row = (
            seed,
            ep.total_return,
            float((ep.rewards[:H] * disc[:H]).sum()),
            im_h,
            im_t,
            float((ep.rewards * disc).sum()),
        )
        rows.append(row)
        print("| " + " | ".join([str(row[0])] + [f"{v:.1f}" for v in row[1:]]) + " |")
    m = np.array([r[1:] for r in rows]).mean(0)
    print("| mean | " + " | ".join(f"{v:.1f}" for v in m) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
