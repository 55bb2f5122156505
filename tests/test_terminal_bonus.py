"""The terminal bonus (BPSConfig.terminal_reward_scale): its posterior, where rollouts pay it,
how the world model splits terminal steps from the step reward model, and its config rules."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from agents import BayesPolicySearchAgent
from bayes_policy_search import thesis_config
from bayes_policy_search.evaluation import Episode
from bayes_policy_search.model_checks import one_step_error
from bayes_policy_search.world_model import terminal_bonus_posterior
from tests.test_agent import tiny


def test_posterior_equals_one_observation_at_a_time():
    """Conjugate Gaussian: the closed form against Bayes' rule applied per observation."""
    g = torch.Generator().manual_seed(0)
    e = 100 + torch.randn(5, generator=g, dtype=torch.float64)
    v = torch.rand(5, generator=g, dtype=torch.float64) + 0.1
    mean, var = 100.0, 100.0**2  # the prior: optimistic
    for ei, vi in zip(e.tolist(), v.tolist()):
        k = var / (var + vi)
        mean, var = mean + k * (ei - mean), (1 - k) * var
    got = terminal_bonus_posterior(e, v, 100.0)
    assert got[0] == pytest.approx(mean, rel=1e-12) and got[1] == pytest.approx(var, rel=1e-12)
    assert terminal_bonus_posterior(e[:0], v[:0], 100.0) == (100.0, 1e4)  # no data: the prior


def _mountaincar(**kw):
    config = tiny(
        "MountainCarContinuous-v0", episodes=1, imagined_termination=True,
        terminal_reward_scale=100.0, reward_prior=None, max_episode_steps=30, **kw,
    )  # fmt: skip
    return BayesPolicySearchAgent("MountainCarContinuous-v0", config, seed=0).learn()


def test_rollouts_pay_each_particle_its_bonus_on_the_step_that_ends_it():
    agent = _mountaincar()
    world = agent.world
    world.fit()
    world.terminal_bonus = (7.0, 4.0)  # sd 2
    g = torch.Generator().manual_seed(1)
    starts = world.sample_start_states(3, g)
    thetas = torch.randn(2, agent.policy.num_params, generator=g, dtype=torch.float64)
    runs = {}
    for name, fn in {
        "never": lambda s, a, s2: torch.zeros(s.shape[0], dtype=torch.bool),
        "at 0": lambda s, a, s2: torch.ones(s.shape[0], dtype=torch.bool),
    }.items():
        world.terminal_fn = fn
        engine = world.rollout_engine(agent.policy, 4, torch.device("cpu"))
        noise = engine.draw_noise(3, torch.Generator().manual_seed(2))
        runs[name] = (engine.evaluate(thetas, starts, noise, record=True), noise)
    never, _ = runs["never"]
    ends, noise = runs["at 0"]
    bonus = 7.0 + 2.0 * noise.terminal  # (P,), the same for every candidate
    # ended at step 0: the step-0 reward (the same draw as without termination) plus the bonus
    torch.testing.assert_close(ends.particle_returns, never.rewards[:, :, 0] + bonus)
    torch.testing.assert_close(ends.rewards[:, :, 1:], torch.zeros(2, 3, 3, dtype=torch.float64))
    torch.testing.assert_close(never.particle_returns, never.rewards @ engine_discounts(4, agent))


def engine_discounts(H, agent):
    return torch.tensor([agent.config.gamma**t for t in range(H)], dtype=torch.float64)


def test_the_step_model_leaves_out_terminal_steps_and_the_bonus_learns_them():
    agent = _mountaincar()
    world = agent.world
    before = world.fit()
    assert before["model/terminal_steps"] == 0
    prior = (before["model/terminal_bonus_mean"], before["model/terminal_bonus_sd"])
    assert prior == (100.0, 100.0)  # optimistic: an ending not yet seen pays the declared size
    # an episode that reaches the goal on its last step: +100 there, -0.1 a^2 elsewhere
    T = 5
    obs = np.stack([np.linspace(0.3, 0.44, T), np.full(T, 0.04)], 1)
    nxt = np.concatenate([obs[1:], [[0.46, 0.04]]])
    act = np.full((T, 1), 1.0)
    rew = -0.1 * act[:, 0] ** 2
    rew[-1] += 100.0
    world.add_episode(Episode(float(rew.sum()), T, obs, act, rew, nxt, True))
    after = world.fit()
    assert after["model/terminal_steps"] == 1
    s, a, r, s2 = (t[-1:] for t in world.dataset())  # the terminal step, as stored
    mean, var = world.reward_model.predict(world.reward_input(torch.cat([s, a], -1), s2))
    want = terminal_bonus_posterior(r - mean[:, 0], var[:, 0], 100.0)
    assert world.terminal_bonus == pytest.approx(want, rel=1e-12)
    assert abs(world.terminal_bonus[0] - 100.0) < 5 and math.sqrt(world.terminal_bonus[1]) < 5
    # the step model saw every step but that one: it predicts about -0.1 a^2 there, not +100
    assert abs(float(mean[0, 0])) < 5


@pytest.mark.parametrize(
    ("kwargs", "fragment"),
    [
        ({"imagined_termination": False}, "needs reward='learned' and imagined_termination=True"),
        ({"reward": "known"}, "needs reward='learned' and imagined_termination=True"),
        ({"terminal_reward_scale": -1.0}, "terminal_reward_scale must be > 0"),
    ],
)
def test_config_rules(kwargs, fragment):
    base = {"imagined_termination": True, "terminal_reward_scale": 100.0, **kwargs}
    with pytest.raises(ValueError, match=fragment) as e:
        config = thesis_config("MountainCarContinuous-v0", **base)
        BayesPolicySearchAgent("MountainCarContinuous-v0", config)
    assert "\n" not in str(e.value)


def test_one_step_reward_error_counts_the_bonus_on_terminal_steps():
    agent = _mountaincar()
    world = agent.world
    world.fit()
    T = 3
    obs = np.array([[0.40, 0.04], [0.42, 0.04], [0.44, 0.04]])
    nxt = np.array([[0.42, 0.04], [0.44, 0.04], [0.46, 0.04]])
    act = np.ones((T, 1))
    rew = np.array([-0.1, -0.1, 99.9])
    ep = Episode(float(rew.sum()), T, obs, act, rew, nxt, True)
    x = torch.as_tensor(np.concatenate([obs, act], -1))
    mean, _ = world.reward_model.predict(world.reward_input(x, torch.as_tensor(nxt)))
    pred = mean[:, 0] + torch.tensor([0.0, 0.0, world.terminal_bonus[0]])
    want = float((pred - torch.as_tensor(rew)).pow(2).mean().sqrt())
    assert one_step_error(world, ep)["model/reward_rmse"] == pytest.approx(want, rel=1e-12)
