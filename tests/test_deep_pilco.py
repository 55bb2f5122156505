"""Deep PILCO: the dropout network, particle rollouts with resampling, and the agent surface."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import gymnasium
import numpy as np
import pytest
import torch

import agents.pilco_base as pilco_base
from agents import persistence
from agents.deep_pilco import (
    DeepPILCOAgent,
    DeepPILCOConfig,
    DropoutBNN,
    deep_pilco_config,
    particle_rollout,
)
from agents.pilco import PILCOAgent, PILCOConfig
from agents.pilco_control import RBFController, saturating_cost
from tests.test_pilco import assert_same_run

F64 = torch.float64


def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def test_masks_are_fixed_per_particle_and_scale_by_keep_probability():
    g = _gen(0)
    net = DropoutBNN(3, 2, (32, 32), 0.2, generator=g)
    masks = net.sample_masks((6,), g)
    assert [m.shape for m in masks] == [(6, 32), (6, 32)]
    assert set(torch.unique(masks[0]).tolist()) <= {0.0, 1 / 0.8}
    x = torch.randn(1, 3, generator=g).expand(6, 3)
    y1, y2 = net(x, masks), net(x, masks)
    assert torch.equal(y1, y2)  # the same sampled networks
    assert not torch.allclose(y1[0], y1[1])  # particles carry different networks
    assert torch.equal(net(x), net(x))  # no masks: the mean network


def test_network_fits_a_smooth_function():
    g = _gen(1)
    X = torch.rand(300, 2, generator=g, dtype=F64) * 4 - 2
    Y = torch.stack([torch.sin(X[:, 0]), 0.5 * X[:, 0] * X[:, 1]], -1)
    net = DropoutBNN(2, 2, (64, 64), 0.05, generator=g)
    loss = net.fit(X, Y, steps=600, batch=64, lr=3e-3, weight_decay=1e-5, generator=g)
    assert np.isfinite(loss)
    with torch.no_grad():
        rmse = ((net(X).double() - Y) ** 2).mean(0).sqrt()
    assert torch.all(rmse < 0.25 * Y.std(0)), rmse
    assert torch.all(net.noise_std < 0.5 * torch.as_tensor(Y.std(0), dtype=torch.float32))


class _Shift:
    """A stand-in model: delta = shift, no noise."""

    noise_std = torch.zeros(2)

    def __init__(self, shift: torch.Tensor) -> None:
        self.shift = shift

    def __call__(self, x, masks):
        return self.shift.expand(*x.shape[:-1], 2)


def _whitened(shape, g):
    """Standard normal draws whose sample mean is 0 and sample covariance I, per group."""
    z = torch.randn(*shape, generator=g, dtype=F64)
    z = z - z.mean(-2, keepdim=True)
    cov = z.transpose(-1, -2) @ z / (shape[-2] - 1)
    return z @ torch.linalg.inv(torch.linalg.cholesky(cov)).transpose(-1, -2)


def test_resampling_keeps_the_particles_mean_and_covariance():
    g = _gen(2)
    controller = RBFController(2, 1, 4, [-1.0], [1.0], generator=g)
    x0 = torch.randn(3, 50, 2, generator=g, dtype=F64) * torch.tensor([0.5, 2.0], dtype=F64)
    shift = torch.tensor([0.3, -0.1], dtype=F64)
    z = _whitened((1, 3, 50, 2), g)
    seen = []

    def cost(x):
        seen.append(x)
        return saturating_cost(x, torch.zeros(2, dtype=F64), torch.ones(2, dtype=F64), 1.0)

    costs = particle_rollout(_Shift(shift), controller, x0, [], torch.zeros(1, 3, 50, 2), z, cost)
    assert costs.shape == (1, 3)
    x1 = seen[0]
    moved = x0 + shift
    torch.testing.assert_close(x1.mean(1), moved.mean(1))
    d, d1 = moved - moved.mean(1, keepdim=True), x1 - x1.mean(1, keepdim=True)
    torch.testing.assert_close(
        d1.transpose(-1, -2) @ d1, d.transpose(-1, -2) @ d, atol=1e-5, rtol=1e-6
    )
    torch.testing.assert_close(costs[0], cost(x1).mean(-1))


TINY = DeepPILCOConfig(
    episodes=2,
    horizon=5,
    basis_functions=5,
    particles=4,
    start_components=2,
    hidden=(16, 16),
    model_steps=20,
    model_batch=16,
    policy_steps=3,
    eval_episodes=2,
    max_episode_steps=20,
)


@pytest.fixture(scope="module")
def trained() -> DeepPILCOAgent:
    return DeepPILCOAgent("Pendulum-v1", TINY, seed=0).learn()


def test_history_and_evaluation_on_a_separate_env(monkeypatch):
    seen = []
    real = pilco_base.evaluate

    def spy(agent, env, **kw):
        seen.append(env)
        return real(agent, env, **kw)

    monkeypatch.setattr(pilco_base, "evaluate", spy)
    agent = DeepPILCOAgent("Pendulum-v1", TINY, seed=0).learn()
    assert agent.eval_env is not agent.env and seen and all(e is agent.eval_env for e in seen)
    assert [h["episode"] for h in agent.history] == [1, 2]
    assert all({"return", "steps", "eval/mean_return"} <= set(h) for h in agent.history)
    assert np.isfinite(agent.history[1]["train/expected_cost"])


def test_predict_shapes(trained):
    a, state = trained.predict(np.zeros(3), state=None, episode_start=np.array([True]))
    assert a.shape == (1,) and state is None
    assert trained.predict(np.zeros((5, 3)))[0].shape == (5, 1)
    with pytest.raises(ValueError, match="shape"):
        trained.predict(np.zeros((2, 2)))
    with pytest.raises(ValueError, match="NaN"):
        trained.predict(np.full(3, np.nan))


def test_save_load_round_trip(trained, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    trained.save("x.pt")
    assert persistence.read_checkpoint(Path("x.pt"))["agent"] == "DeepPILCOAgent"
    loaded = DeepPILCOAgent.load("x.pt")
    obs = np.random.default_rng(0).normal(size=(9, 3))
    assert np.array_equal(trained.predict(obs)[0], loaded.predict(obs)[0])
    x = torch.randn(4, 4, generator=_gen(3), dtype=F64)
    with torch.no_grad():
        assert torch.equal(trained.model(x), loaded.model(x))
    assert loaded.history == trained.history
    with pytest.raises(ValueError, match="not a DeepPILCOAgent checkpoint"):
        trained_pilco = PILCOAgent("Pendulum-v1", PILCOConfig())
        trained_pilco.save("p.pt")
        DeepPILCOAgent.load("p.pt")


def test_same_seed_same_result(trained):
    again = DeepPILCOAgent("Pendulum-v1", TINY, seed=0).learn()
    keys = ("return", "eval/mean_return", "train/expected_cost", "model/train_nll")
    assert [[h.get(k) for k in keys] for h in again.history] == [
        [h.get(k) for k in keys] for h in trained.history
    ]


def test_resume_is_bit_identical(tmp_path):
    """Stopped after 2 of 3 episodes (a fitted network to continue from), resumed and
    continued: the uninterrupted run, exactly; a truncated newest checkpoint falls back."""
    small = dataclasses.replace(TINY, episodes=3, eval_episodes=1, max_episode_steps=10)
    uninterrupted = DeepPILCOAgent("Pendulum-v1", small, seed=0).learn()
    DeepPILCOAgent("Pendulum-v1", small, seed=0).learn(2, checkpoint_dir=tmp_path)
    resumed = DeepPILCOAgent.resume(tmp_path).learn(checkpoint_dir=tmp_path)
    assert_same_run(resumed, uninterrupted)
    current = tmp_path / "checkpoint.pt"
    current.write_bytes(current.read_bytes()[:-10])
    with pytest.raises(ValueError, match="corrupt or truncated"):
        DeepPILCOAgent.load(current)
    with pytest.warns(RuntimeWarning, match=r"checkpoint\.prev\.pt"):
        assert DeepPILCOAgent.resume(tmp_path).num_episodes == 2


def test_bad_input():
    with pytest.raises(ValueError, match="continuous actions"):
        DeepPILCOAgent("CartPole-v1", TINY)
    with pytest.raises(ValueError, match="particles must be >= 2"):
        DeepPILCOConfig(particles=1)
    with pytest.raises(ValueError, match="dropout"):
        DeepPILCOConfig(dropout=1.0)
    with pytest.raises(ValueError, match="must be a DeepPILCOConfig"):
        DeepPILCOAgent("Pendulum-v1", PILCOConfig())
    env = gymnasium.make("MountainCarContinuous-v0")
    agent = DeepPILCOAgent(env, deep_pilco_config("MountainCarContinuous-v0", policy_steps=0))
    assert agent.config.start_components == 1 and agent.eval_env is not env
