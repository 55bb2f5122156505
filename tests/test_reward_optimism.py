"""The optimistic reward bonus (BPSConfig.reward_optimism): its cap, the engines it reaches,
checkpoints, and its config rules, with those of the other learned-reward settings. The
rollout equation itself is tested against the slow per-particle loop in tests/test_rollout.py."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from agents import BayesPolicySearchAgent
from bayes_policy_search import thesis_config
from bayes_policy_search.envs.rewards import pendulum_reward
from bayes_policy_search.evaluation import Episode
from tests.test_agent import tiny


def test_cap_is_the_largest_reward_fitted_and_every_engine_gets_it(tmp_path):
    agent = BayesPolicySearchAgent("Pendulum-v1", tiny(reward_optimism=2.0), seed=0).learn()
    world = agent.world
    rewards = world.dataset()[2]
    assert world.reward_seen_max == pytest.approx(float(rewards.max()), rel=0, abs=0)
    engine, judge = world.search_engines(agent.policy)
    assert engine.reward_optimism == judge.reward_optimism == (2.0, float(rewards.max()))
    agent.save(tmp_path / "agent.pt")
    loaded = BayesPolicySearchAgent.load(tmp_path / "agent.pt")
    assert loaded.world.reward_seen_max == world.reward_seen_max
    plain = world.rollout_engine(agent.policy, 5, torch.device("cpu"), optimistic=False)
    assert plain.reward_optimism is None  # the models' own prediction, for diagnostics
    off = BayesPolicySearchAgent("Pendulum-v1", tiny(), seed=0).learn()
    assert off.world.search_engines(off.policy)[0].reward_optimism is None


def test_the_bonus_raises_imagined_returns_off_the_data():
    agent = BayesPolicySearchAgent("Pendulum-v1", tiny(reward_optimism=2.0), seed=0).learn()
    world = agent.world
    g = torch.Generator().manual_seed(1)
    starts = world.sample_start_states(5, g)
    thetas = torch.randn(3, agent.policy.num_params, generator=g, dtype=torch.float64)
    on = world.rollout_engine(agent.policy, 5, torch.device("cpu"))
    noise = on.draw_noise(5, g)
    world.config = world.config.replace(reward_optimism=0.0)
    off = world.rollout_engine(agent.policy, 5, torch.device("cpu"))
    r_on = on.evaluate(thetas, starts, noise).particle_returns
    r_off = off.evaluate(thetas, starts, noise).particle_returns
    assert bool((r_on >= r_off).all()) and bool((r_on > r_off + 1e-6).any())


def test_mountaincar_cap_leaves_out_the_terminal_steps():
    """With the terminal bonus the step model never sees the goal's reward; neither does the
    cap, so the bonus cannot lift a step reward towards the +100 that ends an episode."""
    config = tiny("MountainCarContinuous-v0", episodes=1, max_episode_steps=30, reward_optimism=1.0)
    agent = BayesPolicySearchAgent("MountainCarContinuous-v0", config, seed=0).learn()
    world = agent.world
    obs = np.array([[0.40, 0.04], [0.42, 0.04], [0.44, 0.04]])
    nxt = np.array([[0.42, 0.04], [0.44, 0.04], [0.46, 0.04]])
    rew = np.array([-0.1, -0.1, 99.9])  # the last step reaches the goal
    world.add_episode(Episode(float(rew.sum()), 3, obs, np.ones((3, 1)), rew, nxt, True))
    world.fit()
    obs, act, rew, nxt = world.dataset()
    ends = world.terminal_fn(obs, act, nxt).bool()
    assert int(ends.sum()) == 1
    assert world.reward_seen_max == pytest.approx(float(rew[~ends].max()), rel=0, abs=0)
    assert world.reward_seen_max < 1


@pytest.mark.parametrize(
    "kwargs",
    [{"reward_linear_features": True}, {"reward_prior": {}}, {"reward_prior_mean": "zero"}],
    ids=["reward_linear_features", "reward_prior", "reward_prior_mean"],
)
def test_learned_reward_settings_with_a_known_reward_are_an_error(kwargs):
    """A setting of the learned reward model is never silently dropped for a known reward,
    whether the config asks for it or a user's reward_fn makes it known ("auto")."""
    name = next(iter(kwargs))
    config = thesis_config("Pendulum-v1", reward="known", **kwargs)
    with pytest.raises(ValueError, match=f"{name} is a setting of the learned reward") as e:
        BayesPolicySearchAgent("Pendulum-v1", config)
    assert "\n" not in str(e.value)
    with pytest.raises(ValueError, match=f"{name} is a setting of the learned reward"):
        BayesPolicySearchAgent(
            "Pendulum-v1", thesis_config("Pendulum-v1", **kwargs), reward_fn=pendulum_reward
        )
    # with the learned reward both are used, not refused
    BayesPolicySearchAgent("Pendulum-v1", thesis_config("Pendulum-v1", reward="learned", **kwargs))


@pytest.mark.parametrize(
    ("kwargs", "fragment"),
    [
        ({"reward": "known"}, "reward_optimism=2.0 is a bonus on the learned reward"),
        ({"reward_optimism": -1.0}, "reward_optimism must be >= 0"),
    ],
)
def test_config_rules(kwargs, fragment):
    with pytest.raises(ValueError, match=fragment) as e:
        config = thesis_config("Pendulum-v1", **{"reward_optimism": 2.0, **kwargs})
        BayesPolicySearchAgent("Pendulum-v1", config)
    assert "\n" not in str(e.value)
