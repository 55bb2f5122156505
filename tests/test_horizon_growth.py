"""A fitness horizon that grows with the real episodes (config.horizon_max)."""

from __future__ import annotations

import numpy as np
import pytest

from agents import BayesPolicySearchAgent
from bayes_policy_search import BPSConfig, thesis_config
from bayes_policy_search.optim.cmaes import CMAESConfig
from bayes_policy_search.resources import rollout_bytes


def tiny(**kw) -> BPSConfig:
    base = dict(
        episodes=3, horizon=5, horizon_max=12, particles=3, features=8, reward_features=8,
        fit_iterations=5, max_episode_steps=25, eval_episodes=1, eval_particles=4,
        visited_starts=0.5, cmaes=CMAESConfig(popsize=4, generations=2),
    )  # fmt: skip
    base.update(kw)
    return thesis_config("Pendulum-v1", **base)


def _reference_horizon(lengths, random_episodes, horizon, horizon_max):
    """Slow and obvious: the longest policy episode, no shorter than H, no longer than the cap."""
    longest = 0
    for i, n in enumerate(lengths):
        if i >= random_episodes and n > longest:
            longest = n
    if longest < horizon:
        return horizon
    if longest > horizon_max:
        return horizon_max
    return longest


def test_horizon_is_the_longest_policy_episode_within_its_bounds():
    agent = BayesPolicySearchAgent("Pendulum-v1", tiny(), seed=0)
    agent.learn(1)  # the random episode does not count
    assert agent.world.horizon == 5
    real = agent.world.data["obs"]
    for lengths in ([25, 3], [25, 8], [25, 8, 30, 3], [25, 12, 11], [25, 13, 2], [4, 4, 4]):
        agent.world.data["obs"] = [np.zeros((n, 3)) for n in lengths]
        assert agent.world.horizon == _reference_horizon(lengths, 1, 5, 12), lengths
    agent.world.data["obs"] = real
    fixed = BayesPolicySearchAgent("Pendulum-v1", tiny(horizon_max=None), seed=0)
    fixed.learn(2)
    assert fixed.world.horizon == 5  # the default: the thesis's fixed H


def test_agent_searches_judges_and_draws_visited_starts_over_the_grown_horizon():
    agent = BayesPolicySearchAgent("Pendulum-v1", tiny(), seed=1).learn()
    # epoch 2 follows the random episode only (H = 5); epoch 3 a 25-step policy episode (12)
    assert [h.get("rollout/horizon") for h in agent.history] == [None, 5, 12]
    rew = agent.world.data["rew"][2]
    real_h = float(np.sum(rew[:12] * agent.config.gamma ** np.arange(12)))
    assert agent.history[2]["rollout/real_return_H"] == pytest.approx(real_h, rel=1e-12)
    # visited starts come from step 12 on of the policy episodes
    policy_obs = [o.round(12).tolist() for o in agent.world.data["obs"][1:]]
    late = {tuple(r) for o in policy_obs for r in o[12:]}
    early = {tuple(r) for o in policy_obs for r in o[:12]}
    rows = [
        tuple(r)
        for r in agent.world.sample_start_states(40, agent.rollout_generator)
        .numpy()
        .round(12)
        .tolist()
    ]
    assert all(r in late for r in rows[20:]) and not any(r in early for r in rows)
    fixed = BayesPolicySearchAgent("Pendulum-v1", tiny(horizon_max=None), seed=1).learn()
    assert [h.get("rollout/horizon") for h in fixed.history] == [None, 5, 5]


def test_horizon_max_must_exceed_the_horizon():
    with pytest.raises(ValueError, match="horizon_max \\(5\\) must exceed horizon \\(5\\)"):
        tiny(horizon_max=5)
    with pytest.raises(ValueError, match="horizon_max must be an integer >= 1"):
        tiny(horizon_max=0)


def test_memory_check_counts_the_largest_horizon():
    assert rollout_bytes(BPSConfig(horizon=5, horizon_max=50), 3) == rollout_bytes(
        BPSConfig(horizon=50), 3
    )
