"""incumbent_own_fit: a kept policy's belief input tracks the fit it was chosen under."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from agents import BayesPolicySearchAgent
from bayes_policy_search.belief import DenseBelief
from bayes_policy_search.belief_embedding import BeliefEmbedding
from bayes_policy_search.rollout import RolloutEngine
from tests.test_agent import tiny
from tests.test_checkpoint import _same, _state
from tests.test_rollout import S, _fitted_models, _policy

f64 = torch.float64


def _engine(input_models=None, K=3):
    dyn, rew = _fitted_models(seed=0)
    policy = _policy(K)
    emb = BeliefEmbedding([dyn, rew], K, torch.Generator().manual_seed(5), [True, False])
    engine = RolloutEngine(
        dyn, policy, horizon=6, gamma=0.9, reward_model=rew, embedding=emb,
        input_models=input_models,
    )  # fmt: skip
    return engine, policy, emb, (dyn, rew)


def _draws(engine, policy, C=3, P=4):
    g = torch.Generator().manual_seed(1)
    thetas = torch.randn(C, policy.num_params, generator=g, dtype=f64)
    s0 = torch.randn(P, S, generator=g, dtype=f64)
    return thetas, s0, engine.draw_noise(P, g)


def test_the_policy_sees_the_input_models_beliefs_along_its_imagined_path():
    """The slow, obvious version: per particle, real-episode beliefs (DenseBelief) of the
    input models, updated with the recorded imagined transitions as a real episode's are,
    give the embedding the policy acted on."""
    other = list(_fitted_models(seed=7))  # same shapes, another fit
    engine, policy, emb, _ = _engine(other)
    thetas, s0, noise = _draws(engine, policy)
    res = engine.evaluate(thetas, s0, noise, record=True)
    dyn_in, rew_in = other
    for c in range(thetas.shape[0]):
        policy.set_flat(thetas[c])
        for p in range(s0.shape[0]):
            beliefs = [DenseBelief(dyn_in), DenseBelief(rew_in)]
            for t in range(engine.horizon):
                s, s_next = res.states[c, p, t], res.states[c, p, t + 1]
                a = policy(s.reshape(1, -1), emb(beliefs))[0]
                torch.testing.assert_close(a, res.actions[c, p, t], rtol=0, atol=1e-9)
                x = torch.cat([s, res.actions[c, p, t]])
                beliefs[0].observe_raw(x, dyn_in.targets(x, s_next))
                beliefs[1].observe_input(x)
    plain, *_ = _engine(None)
    assert not torch.allclose(plain.evaluate(thetas, s0, noise).returns, res.returns)


def test_input_models_that_are_the_simulating_ones_change_nothing():
    plain, policy, _, models = _engine(None)
    same, *_ = _engine(None)
    same.input_models = list(models)  # the simulating models themselves
    same.dynamics, same.reward_model = plain.dynamics, plain.reward_model
    thetas, s0, noise = _draws(plain, policy)
    a = plain.evaluate(thetas, s0, noise).particle_returns
    b = same.evaluate(thetas, s0, noise).particle_returns
    torch.testing.assert_close(a, b, rtol=0, atol=1e-9)


def test_input_models_of_another_layout_are_refused():
    dyn, rew = _fitted_models(seed=0)
    mismatched = type(dyn)(dyn.in_dim + 1, S, 12, delta=True)  # another input dim
    with pytest.raises(ValueError, match="input_models must match"):
        _engine([mismatched, rew])


def _always_keep(own_fit, **kw):
    # a margin no candidate can beat: every check keeps the incumbent
    settings = dict(episodes=5, eval_episodes=1, keep_incumbent=True, incumbent_margin=1e9)
    return tiny(**{**settings, "incumbent_own_fit": own_fit, **kw})


@pytest.mark.parametrize("workers", [1, 2])
def test_a_kept_incumbent_evaluates_exactly_as_when_it_was_chosen(workers):
    agent = BayesPolicySearchAgent("Pendulum-v1", _always_keep(True), seed=3, workers=workers)
    try:
        agent.learn()
    finally:
        agent.close()
    hist = agent.history
    assert [h.get("cmaes/kept_incumbent") for h in hist[2:]] == [1.0, 1.0, 1.0]
    chosen = hist[1]["eval/mean_return"]  # the first policy episode's policy, kept since
    for h in hist[2:]:
        assert h["eval/mean_return"] == pytest.approx(chosen, rel=1e-9, abs=1e-9)


def test_without_it_the_refit_changes_what_a_kept_incumbent_does():
    agent = BayesPolicySearchAgent("Pendulum-v1", _always_keep(False), seed=3)
    agent.learn()
    evals = [h["eval/mean_return"] for h in agent.history[1:]]
    assert [h.get("cmaes/kept_incumbent") for h in agent.history[2:]] == [1.0, 1.0, 1.0]
    assert max(evals) - min(evals) > 1e-6


def test_the_policy_models_are_kept_copies_not_the_refitted_ones():
    agent = BayesPolicySearchAgent("Pendulum-v1", _always_keep(True, episodes=3), seed=3)
    agent.learn()
    w = agent.world
    assert w.policy_models is not None and w.policy_models[0] is not w.dynamics
    omega = w.dynamics.features.omega
    torch.testing.assert_close(w.policy_models[0].features.omega, omega)  # same draw
    assert not torch.equal(w.policy_models[0].posterior.chol, w.dynamics.posterior.chol)


def test_off_there_are_no_policy_models():
    # (on with the belief input off is a config error: test_agent.py)
    agent = BayesPolicySearchAgent("Pendulum-v1", _always_keep(False, episodes=3), seed=3)
    agent.learn()
    assert agent.world.policy_models is None


def test_resume_with_own_fit_continues_bit_for_bit(tmp_path):
    cfg = dataclasses.replace(_always_keep(True), incumbent_margin=0.0)
    full = BayesPolicySearchAgent("Pendulum-v1", cfg, seed=5).learn(checkpoint_dir=tmp_path / "a")
    BayesPolicySearchAgent("Pendulum-v1", cfg, seed=5).learn(3, checkpoint_dir=tmp_path / "b")
    resumed = BayesPolicySearchAgent.resume(tmp_path / "b")
    assert resumed.world.policy_models is not None
    resumed.learn(checkpoint_dir=tmp_path / "b")
    _same(_state(full), _state(resumed))
