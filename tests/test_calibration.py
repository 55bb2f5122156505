"""Held-out variance recalibration: blr.temper and calibration.heldout_scale against slow,
obvious versions (a refit with weighted data, a brute-force search of the NLL)."""

from __future__ import annotations

import math

import pytest
import torch

from bayes_policy_search.models import blr, calibration
from bayes_policy_search.models.regressor import BLRRegressor

f64 = torch.float64


def _data(N=40, D=12, M=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    phi = torch.randn(2, N, D, generator=g, dtype=f64) / math.sqrt(D)
    y = torch.randn(2, N, M, generator=g, dtype=f64)
    return phi, y


def test_temper_scales_covariance_keeps_mean_and_updates_with_the_noise():
    phi, y = _data()
    noise_var, prior_var = 0.3, 2.0
    post = blr.fit_posterior(phi, y, noise_var, prior_var)
    s2 = torch.tensor([4.0, 9.0], dtype=f64)
    tp = blr.temper(post, s2)
    D = phi.shape[-1]
    # slow: the data with noise variance s2 * noise_var and the prior variance s2 * prior_var
    for g in range(2):
        cov = torch.linalg.inv(
            torch.eye(D, dtype=f64) / (s2[g] * prior_var) + phi[g].T @ phi[g] / (s2[g] * noise_var)
        )
        mean = cov @ phi[g].T @ y[g] / (s2[g] * noise_var)
        torch.testing.assert_close(tp.noise_var[g] * torch.cholesky_inverse(tp.chol[g]), cov)
        torch.testing.assert_close(blr.posterior_mean(tp)[g], mean)
        torch.testing.assert_close(
            blr.posterior_mean(tp)[g], blr.posterior_mean(post)[g], rtol=1e-10, atol=1e-12
        )
        # one more observation, with the untempered noise
        x_new, y_new = torch.randn(D, dtype=f64), torch.randn(2, dtype=f64)
        prec = torch.linalg.inv(cov) + torch.outer(x_new, x_new) / noise_var
        cov1 = torch.linalg.inv(prec)
        mean1 = cov1 @ (torch.linalg.inv(cov) @ mean + torch.outer(x_new, y_new) / noise_var)
        up = blr.update(tp, x_new.expand(2, D), y_new.expand(2, 2))
        torch.testing.assert_close(up.noise_var[g] * torch.cholesky_inverse(up.chol[g]), cov1)
        torch.testing.assert_close(blr.posterior_mean(up)[g], mean1)
        # refactorisation from the tempered statistics gives the same factor
        torch.testing.assert_close(blr.refactorize(up).chol[g], up.chol[g])
    xs = torch.randn(2, 5, D, dtype=f64)
    _, v = blr.predict(post, xs, include_noise=False)
    _, vt = blr.predict(tp, xs, include_noise=False)
    torch.testing.assert_close(vt, v * s2[:, None])
    assert blr.temper(post, 1.0) is post
    with pytest.raises(ValueError, match="scale2"):
        blr.temper(post, torch.tensor([1.0, -1.0], dtype=f64))


def test_heldout_nll_equals_gaussian_density():
    g = torch.Generator().manual_seed(1)
    r2 = torch.rand(3, 7, 2, generator=g, dtype=f64)
    q = torch.rand(3, 7, 2, generator=g, dtype=f64)
    noise = torch.rand(3, generator=g, dtype=f64) + 0.1
    scale = torch.tensor([1.0, 2.5], dtype=f64)
    got = calibration.heldout_nll(r2, q, noise, scale)
    for gi in range(3):
        for k in range(2):
            v = noise[gi] * (1 + scale[k] ** 2 * q[gi])
            want = (0.5 * (v.log() + r2[gi] / v)).mean()
            torch.testing.assert_close(got[gi, k], want)


@pytest.mark.parametrize("shared", [False, True])
def test_heldout_scale_is_the_grid_minimiser_and_grows_off_the_data(shared):
    g = torch.Generator().manual_seed(2)
    f = lambda x: torch.stack([torch.sin(3 * x[:, 0]), torch.cos(2 * x[:, 1])], -1)  # noqa: E731
    x = torch.rand(200, 2, generator=g, dtype=f64) * 0.5  # the data: a corner of the box
    m = BLRRegressor(2, 2, 30, shared_covariance=shared, seed=0)
    m.fit(x, f(x) + 0.01 * torch.randn(200, 2, generator=g, dtype=f64), iterations=50)
    ones = torch.ones(m.num_groups, dtype=f64)
    x_in = torch.rand(100, 2, generator=g, dtype=f64) * 0.5
    x_out = 1.0 + torch.rand(100, 2, generator=g, dtype=f64)  # far from it
    k_out = calibration.heldout_scale(m, x_out, f(x_out), current=ones, max_scale=100.0)
    k_in = calibration.heldout_scale(m, x_in, f(x_in), current=ones, max_scale=100.0)
    assert k_out.shape == (m.num_groups,) and (k_out >= 1).all() and (k_out <= 100).all()
    assert (k_out > k_in).all()
    # slow: the NLL by hand at every grid scale, through the model's own predictive
    grid = torch.logspace(0, 2, calibration.GRID_POINTS, dtype=f64)
    xn = m.normalize_inputs(x_out)
    mean, var = m.predict_normalized(xn)
    t = m.targets(x_out, f(x_out))
    noise = m.posterior.noise_var
    best = []
    for gi in range(m.num_groups):
        cols = slice(None) if shared else slice(gi, gi + 1)
        q = var[:, cols] / noise[gi] - 1
        nll = []
        for k in grid:
            v = noise[gi] * (1 + k**2 * q)
            nll.append((0.5 * (torch.log(v) + (t - mean)[:, cols] ** 2 / v)).mean())
        best.append(grid[int(torch.stack(nll).argmin())])
    torch.testing.assert_close(k_out, torch.stack(best))
    # relative to the untempered fit: tempering first by k and asking again gives k again
    m.posterior = blr.temper(m.posterior, k_out.pow(2))
    again = calibration.heldout_scale(m, x_out, f(x_out), current=k_out, max_scale=100.0)
    torch.testing.assert_close(again, k_out)


def test_agent_tempers_its_fits_by_the_heldout_scales_and_saves_them(tmp_path):
    import numpy as np

    from agents import BayesPolicySearchAgent
    from bayes_policy_search.world_model import _DATA_KEYS
    from tests.test_agent import tiny

    agent = BayesPolicySearchAgent(
        "Pendulum-v1", tiny(episodes=3, variance_recalibration=30.0), seed=1
    )
    agent.learn()
    h = agent.history
    assert "model/dynamics_variance_scale/0" not in h[0]  # the random episode: no fit yet
    assert all(h[1][f"model/dynamics_variance_scale/{g}"] == 1.0 for g in range(3))  # none held out
    world = agent.world
    k = world.variance_scale["dynamics"]  # chosen on episode 2 by the fit of episode 1
    assert [h[2][f"model/dynamics_variance_scale/{g}"] for g in range(3)] == k.tolist()
    assert (k >= 1).all() and (k > 1).any() and world.fit_episodes == 2
    obs, act, _, nxt = (torch.as_tensor(np.concatenate(world.data[key], 0)) for key in _DATA_KEYS)
    x = torch.cat([obs, act], -1)
    n2 = sum(len(world.data["obs"][i]) for i in range(2))
    tempered = world.dynamics.posterior
    # the fitted posterior is the refit on episodes 1-2, tempered by k^2
    world.dynamics.fit(x[:n2], nxt[:n2], fit_hyperparameters=False)
    torch.testing.assert_close(tempered.chol, world.dynamics.posterior.chol / k[:, None, None])
    world.dynamics.posterior = tempered
    agent.save(tmp_path / "agent.pt")
    loaded = BayesPolicySearchAgent.load(tmp_path / "agent.pt")
    assert torch.equal(loaded.world.variance_scale["dynamics"], k)
    assert loaded.world.fit_episodes == 2
    xq = torch.as_tensor(np.random.RandomState(0).uniform(-1, 1, size=(5, 4)))
    assert torch.equal(loaded.world.dynamics.predict(xq)[1], world.dynamics.predict(xq)[1])
