"""feature_draws: E random-feature draws of the fitted models, particles dealt over them."""

from __future__ import annotations

import pytest
import torch

from agents import BayesPolicySearchAgent
from bayes_policy_search.config import BPSConfig
from bayes_policy_search.ensemble import EnsembleEngine, deal
from bayes_policy_search.models import BLRRegressor
from bayes_policy_search.rollout import RolloutEngine, RolloutNoise
from tests.test_agent import tiny
from tests.test_checkpoint import _same, _state
from tests.test_rollout import S, _fitted_models, _policy

f64 = torch.float64


def _engines(E, track=True, horizon=6):
    policy = _policy(0)
    engines = []
    for k in range(E):
        dyn, rew = _fitted_models(seed=10 * k)
        engines.append(
            RolloutEngine(
                dyn, policy, horizon=horizon, gamma=0.9, reward_model=rew, track_belief=track
            )
        )
    return policy, engines


def test_deal_covers_every_particle_once():
    for P, E in [(7, 3), (30, 3), (4, 4), (100, 7)]:
        idx = torch.cat(deal(P, E))
        assert sorted(idx.tolist()) == list(range(P))
        assert [len(i) for i in deal(P, E)] == [len(range(k, P, E)) for k in range(E)]


def test_one_draw_is_the_engine_itself():
    policy, (engine,) = _engines(1)
    g = torch.Generator().manual_seed(0)
    thetas = torch.randn(4, policy.num_params, generator=g, dtype=f64)
    s0 = torch.randn(5, S, generator=g, dtype=f64)
    noise = engine.draw_noise(5, g)
    a = engine.evaluate(thetas, s0, noise)
    b = EnsembleEngine([engine]).evaluate(thetas, s0, noise)
    assert torch.equal(a.particle_returns, b.particle_returns)
    assert torch.equal(a.returns, b.returns)


@pytest.mark.parametrize("track", [True, False])
def test_particle_p_runs_on_draw_p_mod_E(track):
    """The slow, obvious version: every particle alone on its draw's engine."""
    E, P = 3, 7
    policy, engines = _engines(E, track=track)
    ens = EnsembleEngine(engines)
    g = torch.Generator().manual_seed(1)
    thetas = torch.randn(3, policy.num_params, generator=g, dtype=f64)
    s0 = torch.randn(P, S, generator=g, dtype=f64)
    noise = ens.draw_noise(P, g)
    res = ens.evaluate(thetas, s0, noise, record=True)
    for p in range(P):
        one = RolloutNoise(noise.dynamics[:, :, p : p + 1], noise.reward[:, :, p : p + 1])
        ref = engines[p % E].evaluate(thetas, s0[p : p + 1], one, record=True)
        torch.testing.assert_close(res.particle_returns[:, p], ref.particle_returns[:, 0])
        torch.testing.assert_close(res.states[:, p], ref.states[:, 0])
        torch.testing.assert_close(res.end_states[:, p], ref.end_states[:, 0])
        assert torch.equal(res.alive[:, p], ref.alive[:, 0])
    torch.testing.assert_close(res.returns, res.particle_returns.mean(-1))
    # the draws differ, so the dealing matters: another draw gives another return
    other = engines[1].evaluate(
        thetas, s0[:1], RolloutNoise(noise.dynamics[:, :, :1], noise.reward[:, :, :1])
    )
    assert not torch.allclose(other.particle_returns[:, 0], res.particle_returns[:, 0])


def test_fewer_particles_than_draws_is_refused():
    policy, engines = _engines(3)
    ens = EnsembleEngine(engines)
    g = torch.Generator().manual_seed(0)
    with pytest.raises(ValueError, match="feature draws"):
        ens.evaluate(torch.zeros(1, policy.num_params, dtype=f64), torch.zeros(2, S, dtype=f64),
                     ens.draw_noise(2, g))  # fmt: skip


def test_redrawn_regressor_keeps_the_kernel_and_redraws_the_features():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(80, 3, generator=g, dtype=f64)
    y = torch.sin(x[:, :2]) + 0.05 * torch.randn(80, 2, generator=g, dtype=f64)
    base = BLRRegressor(3, 2, 40, seed=0)
    base.fit(x, y, iterations=20)
    mean0, _ = base.predict(x)
    other = base.redrawn(7)
    assert base.posterior is not None and other.posterior is None  # the original is intact
    torch.testing.assert_close(base.predict(x)[0], mean0)
    assert not torch.equal(other.features.omega, base.features.omega)
    assert not torch.equal(other.features.phase, base.features.phase)
    for name, p in base.named_parameters():
        assert torch.equal(p, dict(other.named_parameters())[name])
    torch.testing.assert_close(
        other.features.kernel_exact(x[:5], x[:5]), base.features.kernel_exact(x[:5], x[:5])
    )
    other.fit(x, y, fit_hyperparameters=False)
    for name in ("x_mean", "x_std", "y_mean", "y_std"):
        assert torch.equal(getattr(other, name), getattr(base, name))
    mean1, _ = other.predict(x)
    # two approximations of one GP agree on the data, not exactly
    assert (mean1 - y).abs().mean() < 0.1 and not torch.allclose(mean1, mean0)
    assert torch.equal(base.redrawn(7).features.omega, other.features.omega)  # seeded


def test_world_model_fits_every_draw_with_the_first_draws_hyperparameters():
    cfg = tiny(episodes=2, feature_draws=3, eval_episodes=0)
    agent = BayesPolicySearchAgent("Pendulum-v1", cfg, seed=3).learn(2)
    w = agent.world
    assert len(w.draws) == 2
    for dyn, rew in w.draws:
        assert dyn.posterior is not None and rew is not None and rew.posterior is not None
        for mine, first in ((dyn, w.dynamics), (rew, w.reward_model)):
            assert torch.equal(mine.features.log_lengthscale, first.features.log_lengthscale)
            assert torch.equal(mine.log_noise_excess, first.log_noise_excess)
            assert not torch.equal(mine.features.omega, first.features.omega)
    engine, judge = w.search_engines(agent.policy)
    assert isinstance(engine, EnsembleEngine) and engine.num_draws == 3
    assert isinstance(judge, EnsembleEngine)
    assert judge.horizon == agent.config.incumbent_horizon != engine.horizon
    assert engine.engines[1].dynamics is w.draws[0][0]
    single = BayesPolicySearchAgent("Pendulum-v1", tiny(episodes=2, eval_episodes=0), seed=3)
    single.learn(2)
    assert isinstance(single.world.search_engines(single.policy)[0], RolloutEngine)
    # the first draw is the one-draw model: same data, same fit
    torch.testing.assert_close(single.world.dynamics.features.omega, w.dynamics.features.omega)


def test_resume_with_feature_draws_continues_bit_for_bit(tmp_path):
    cfg = tiny(episodes=4, eval_episodes=1, feature_draws=2)
    full = BayesPolicySearchAgent("Pendulum-v1", cfg, seed=5).learn(checkpoint_dir=tmp_path / "a")
    BayesPolicySearchAgent("Pendulum-v1", cfg, seed=5).learn(3, checkpoint_dir=tmp_path / "b")
    resumed = BayesPolicySearchAgent.resume(tmp_path / "b")
    assert len(resumed.world.draws) == 1
    resumed.learn(checkpoint_dir=tmp_path / "b")
    _same(_state(full), _state(resumed))


@pytest.mark.parametrize(
    "kw, match",
    [
        ({"feature_draws": 0}, "feature_draws must be an integer >= 1"),
        ({"feature_draws": 8, "particles": 7}, r"particles \(7\) must be >= feature_draws"),
        ({"feature_draws": 4, "eval_particles": 3}, r"eval_particles \(3\) must be >= feature"),
    ],
)
def test_impossible_feature_draws_are_refused(kw, match):
    with pytest.raises(ValueError, match=match):
        BPSConfig(**kw)
