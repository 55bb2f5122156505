from __future__ import annotations

import math

import pytest
import torch

from bayes_policy_search.models import BLRRegressor, blr

f64 = torch.float64


def _sinc_data(n=100, noise=0.1, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(n, 1, generator=g, dtype=f64) * 8 - 4
    y = torch.sin(5 * x) / x + noise * torch.randn(n, 1, generator=g, dtype=f64)
    return x, y


def test_fit_recovers_noise_level():
    g = torch.Generator().manual_seed(1)
    x = torch.rand(400, 2, generator=g, dtype=f64) * 4 - 2
    f = torch.stack([torch.sin(2 * x[:, 0]) * x[:, 1], torch.cos(x[:, 0] + x[:, 1])], -1)
    true_sd = torch.tensor([0.05, 0.2], dtype=f64)
    y = f + true_sd * torch.randn(400, 2, generator=g, dtype=f64)
    m = BLRRegressor(2, 2, num_features=150)
    m.fit(x, y)
    fitted_sd = m.noise_var.sqrt() * m.y_std
    assert torch.all((fitted_sd / true_sd - 1).abs() < 0.2), fitted_sd


def test_thesis_fig_2_2_uncertainty_inside_and_outside_data():
    x, y = _sinc_data()
    m = BLRRegressor(1, 1, num_features=100)
    m.fit(x, y)
    inside = torch.linspace(-3.8, 3.8, 50, dtype=f64).unsqueeze(-1)
    outside = torch.cat([torch.linspace(-6, -4.5, 10), torch.linspace(4.5, 6, 10)]).to(f64)
    mean_in, var_in = m.predict(inside, include_noise=False)
    _, var_out = m.predict(outside.unsqueeze(-1), include_noise=False)
    truth = torch.sin(5 * inside) / inside
    assert float((mean_in - truth).abs().mean()) < 0.1
    assert float(var_in.sqrt().max()) < 0.2
    assert float(var_out.sqrt().min()) > 3 * float(var_in.sqrt().max())


def test_predict_in_original_units_and_delta_targets():
    g = torch.Generator().manual_seed(2)
    x = torch.randn(300, 3, generator=g, dtype=f64) * torch.tensor([1.0, 10.0, 0.1], dtype=f64)
    y = (
        x[:, :2]
        + 0.5 * torch.sin(x[:, 2:3] * 10)
        + 0.01 * torch.randn(300, 2, generator=g, dtype=f64)
    )
    m = BLRRegressor(3, 2, num_features=60, delta=True)
    m.fit(x, y)
    mean, var = m.predict(x[:20])
    assert mean.shape == (20, 2) and var.shape == (20, 2)
    assert float((mean - y[:20]).abs().max()) < 0.1
    # the predictive equals the raw BLR predictive scaled back by hand
    xn = m.normalize_inputs(x[:20])
    mb, vb = blr.predict(m.posterior, m.phi(xn))
    torch.testing.assert_close(mean[:, 1], x[:20, 1] + mb[1, :, 0] * m.y_std[1] + m.y_mean[1])
    torch.testing.assert_close(var[:, 1], vb[1] * m.y_std[1] ** 2)


def test_shared_covariance_shares_one_variance_per_point():
    g = torch.Generator().manual_seed(3)
    x = torch.randn(200, 2, generator=g, dtype=f64)
    y = torch.stack([x.sum(-1), x.prod(-1)], -1)
    m = BLRRegressor(2, 2, num_features=40, shared_covariance=True, normalize_targets=False)
    m.fit(x, y)
    assert m.posterior.chol.shape == (1, 40, 40) and m.posterior.phi_t_y.shape == (1, 40, 2)
    _, var = m.predict(x[:10])
    torch.testing.assert_close(var[:, 0], var[:, 1])


def test_independent_outputs_equal_separate_regressors():
    g = torch.Generator().manual_seed(4)
    x = torch.randn(100, 2, generator=g, dtype=f64)
    y = torch.stack([torch.sin(x[:, 0]), torch.cos(x[:, 1])], -1)
    both = BLRRegressor(2, 2, num_features=20)
    both.fit(x, y, fit_hyperparameters=False)
    for o in range(2):
        one = BLRRegressor(2, 1, num_features=20)
        with torch.no_grad():
            one.features.omega.copy_(both.features.omega[o : o + 1])
            one.features.phase.copy_(both.features.phase[o : o + 1])
        one.fit(x, y[:, o : o + 1], fit_hyperparameters=False)
        torch.testing.assert_close(one.predict(x)[0][:, 0], both.predict(x)[0][:, o])
        torch.testing.assert_close(one.predict(x)[1][:, 0], both.predict(x)[1][:, o])


def test_state_dict_round_trip_identical_predictions():
    x, y = _sinc_data(50)
    m = BLRRegressor(1, 1, num_features=30, seed=5)
    m.fit(x, y, iterations=20)
    m2 = BLRRegressor(1, 1, num_features=30, seed=99)
    m2.load_state_dict(m.state_dict())
    xs = torch.linspace(-5, 5, 11, dtype=f64).unsqueeze(-1)
    for a, b in zip(m.predict(xs), m2.predict(xs)):
        assert torch.equal(a, b)


def test_noise_floor_holds_on_deterministic_data():
    x = torch.linspace(-1, 1, 50, dtype=f64).unsqueeze(-1)
    m = BLRRegressor(1, 1, num_features=10, noise_std_floor=1e-2)
    m.fit(x, 2 * x)
    assert float(m.noise_var.min()) >= 1e-4 and math.isfinite(m.fit(x, 2 * x).nll_per_point)


@pytest.mark.parametrize(
    ("x", "y", "match"),
    [
        (torch.zeros(5, 3, dtype=f64), torch.zeros(5, 1, dtype=f64), "in_dim=2"),
        (torch.zeros(5, 2, dtype=f64), torch.zeros(4, 1, dtype=f64), r"N=5, O=1"),
        (torch.zeros(0, 2, dtype=f64), torch.zeros(0, 1, dtype=f64), "N = 0"),
        (torch.full((5, 2), math.nan, dtype=f64), torch.zeros(5, 1, dtype=f64), "non-finite"),
        (torch.zeros(5, 2, dtype=f64), torch.full((5, 1), math.inf, dtype=f64), "non-finite"),
    ],
)
def test_fit_bad_input(x, y, match):
    with pytest.raises(ValueError, match=match):
        BLRRegressor(2, 1, num_features=4).fit(x, y)


def test_constructor_bad_input_and_predict_before_fit():
    with pytest.raises(ValueError, match="num_features"):
        BLRRegressor(2, 1, num_features=0)
    with pytest.raises(ValueError, match="noise_std"):
        BLRRegressor(2, 1, noise_std=-1.0)
    with pytest.raises(ValueError, match="delta=True"):
        BLRRegressor(1, 2, delta=True)
    with pytest.raises(RuntimeError, match="call fit"):
        BLRRegressor(2, 1).predict(torch.zeros(1, 2, dtype=f64))


def _pendulum_reward_data(n=300, seed=0):
    g = torch.Generator().manual_seed(seed)
    th = (torch.rand(n, generator=g, dtype=f64) * 2 - 1) * math.pi
    td = (torch.rand(n, generator=g, dtype=f64) * 2 - 1) * 8
    a = (torch.rand(n, generator=g, dtype=f64) * 2 - 1) * 2
    x = torch.stack([th.cos(), th.sin(), td, a], -1)
    return x, -(th**2 + 0.1 * td**2 + 0.001 * a**2).unsqueeze(-1)


def _snr(m):
    return float(m.features.log_signal_std.exp() * m.prior_var.sqrt() / m.noise_var.sqrt())


def test_hyperparameter_penalty_keeps_the_lml_fit_in_bounds():
    x, y = _pendulum_reward_data()
    free = BLRRegressor(4, 1, 150, noise_std_floor=1e-2, max_lengthscale=None, max_snr=None)
    free.fit(x, y)
    # the premise: by LML alone this quadratic target sends a length-scale off to the 1e4s
    assert float(free.features.lengthscale.max()) > 1e3 and _snr(free) > 1e3
    assert float(free.hyperparameter_penalty()) == 0.0
    m = BLRRegressor(4, 1, 150, noise_std_floor=1e-2)
    m.fit(x, y)
    # a soft wall: the fit may lean into it, a few % past the bound in log terms
    log_l = m.features.log_lengthscale.detach()
    assert float(log_l.abs().max()) / math.log(100.0) < 1.1
    assert math.log(_snr(m)) / math.log(500.0) < 1.1


def test_hyperparameter_penalty_formula():
    m = BLRRegressor(3, 1, 8, max_lengthscale=50.0, max_snr=200.0, prior_std=2.0)
    with torch.no_grad():
        m.features.log_lengthscale.copy_(torch.tensor([[0.3, 5.0, -4.5]], dtype=f64))
        m.features.log_signal_std.fill_(3.0)
    slow = 0.0
    for v in [0.3, 5.0, -4.5]:
        slow += (v / math.log(50.0)) ** 30
    sigma = math.sqrt(float(m.noise_var[0]))
    slow += (math.log(math.exp(3.0) * 2.0 / sigma) / math.log(200.0)) ** 30
    assert math.isclose(float(m.hyperparameter_penalty()), slow, rel_tol=1e-12)
    with pytest.raises(ValueError, match="max_snr"):
        BLRRegressor(3, 1, 8, max_snr=0.5)


def test_linear_features_are_the_se_plus_linear_kernel():
    """phi(x) . phi(y) with ``linear=True``: the random features' inner product plus
    ``sl^2 x.y / in_dim``, written out by hand."""
    m = BLRRegressor(3, 2, 40, linear=True, linear_std=1.7)
    plain = BLRRegressor(3, 2, 40)  # the same seed: the same random features
    g = torch.Generator().manual_seed(3)
    x, y = torch.randn(5, 3, generator=g, dtype=f64), torch.randn(4, 3, generator=g, dtype=f64)
    assert m.feature_dim == 43 and plain.feature_dim == 40
    k = m.phi(x) @ m.phi(y).mT  # (G, 5, 4)
    slow = torch.zeros(2, 5, 4, dtype=f64)
    for gi in range(2):
        for i in range(5):
            for j in range(4):
                rff = float(plain.phi(x[i])[gi] @ plain.phi(y[j])[gi])
                slow[gi, i, j] = rff + 1.7**2 * float(x[i] @ y[j]) / 3
    torch.testing.assert_close(k, slow, rtol=1e-12, atol=1e-12)


def test_linear_features_carry_a_linear_trend_past_the_data():
    g = torch.Generator().manual_seed(4)
    x = torch.rand(80, 2, generator=g, dtype=f64) * 2 - 1
    y = (2 * x[:, :1] - x[:, 1:] + 0.2 * torch.sin(3 * x[:, :1])) + 0.01 * torch.randn(
        80, 1, generator=g, dtype=f64
    )
    far = torch.tensor([[4.0, -3.0], [-4.0, 2.0]], dtype=f64)
    truth = 2 * far[:, :1] - far[:, 1:] + 0.2 * torch.sin(3 * far[:, :1])
    errors = {}
    for linear in (False, True):
        m = BLRRegressor(2, 1, 50, linear=linear)
        m.fit(x, y)
        errors[linear] = float((m.predict(far)[0] - truth).abs().max())
    # SE alone returns to the prior mean (errors of several units); SE + linear follows on
    assert errors[True] < 0.5 < 2.0 < errors[False], errors


def test_linear_features_state_dict_round_trip_and_penalty():
    x, y = _sinc_data()
    m = BLRRegressor(1, 1, 30, linear=True, max_snr=200.0)
    m.fit(x, y, iterations=5)
    copy = BLRRegressor(1, 1, 30, linear=True)
    copy.load_state_dict(m.state_dict())
    xq = torch.linspace(-5, 5, 7, dtype=f64).unsqueeze(-1)
    torch.testing.assert_close(copy.predict(xq), m.predict(xq), rtol=0, atol=0)
    with torch.no_grad():
        m.log_linear_std.fill_(4.0)
    sigma = float(m.noise_var[0].sqrt())
    lin = (math.log(math.exp(4.0) / sigma) / math.log(200.0)) ** 30
    se = (math.log(float(m.features.signal_std[0]) / sigma) / math.log(200.0)) ** 30
    ls = (float(m.features.log_lengthscale[0, 0]) / math.log(100.0)) ** 30
    assert math.isclose(float(m.hyperparameter_penalty()), lin + se + ls, rel_tol=1e-10)
    with pytest.raises(ValueError, match="linear_std"):
        BLRRegressor(1, 1, 30, linear=True, linear_std=0.0)


def test_uncentred_targets_return_to_zero_off_the_data():
    # rewards near -8 on the data: centred, the model returns to their mean off the data;
    # scaled by their root mean square only, it returns to zero (the zero-mean weight prior)
    g = torch.Generator().manual_seed(5)
    x = torch.rand(120, 1, generator=g, dtype=f64) * 2 - 1
    y = -8.0 + torch.sin(3 * x) + 0.01 * torch.randn(120, 1, generator=g, dtype=f64)
    # far from the data, averaged over many points: a finite set of random features does not
    # decay to the prior mean at every point, but oscillates about it
    far = torch.cat([torch.linspace(-60, -6, 200), torch.linspace(6, 60, 200)]).to(f64)[:, None]
    near = torch.linspace(-0.9, 0.9, 9, dtype=f64).unsqueeze(-1)
    means = {}
    for center in (True, False):
        m = BLRRegressor(1, 1, 100, center_targets=center)
        m.fit(x, y)
        rms = float(y.square().mean().sqrt())
        assert float(m.y_mean[0]) == (float(y.mean()) if center else 0.0)
        assert math.isclose(float(m.y_std[0]), float(y.std(unbiased=False)) if center else rms)
        # on the data both fit it
        assert float((m.predict(near)[0] - (-8.0 + torch.sin(3 * near))).abs().max()) < 0.1
        means[center] = float(m.predict(far)[0].mean())
    assert abs(means[True] - float(y.mean())) < 1.0, means  # the data's mean, -8
    assert abs(means[False]) < 1.0, means  # zero
    # the default centres exactly when standardising: raw targets keep the zero prior mean
    assert BLRRegressor(1, 1, 4).center_targets
    assert not BLRRegressor(1, 1, 4, normalize_targets=False).center_targets
