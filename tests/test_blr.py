from __future__ import annotations

import math

import pytest
import torch

from bayes_policy_search.models import blr

f64 = torch.float64


def _data(N=40, D=12, M=1, seed=0, batch=()):
    g = torch.Generator().manual_seed(seed)
    phi = torch.randn(*batch, N, D, generator=g, dtype=f64) / math.sqrt(D)
    y = torch.randn(*batch, N, M, generator=g, dtype=f64)
    return phi, y


def test_posterior_equals_closed_form():
    phi, y = _data(M=2)
    noise_var, prior_var = 0.3, 2.0
    post = blr.fit_posterior(phi, y, noise_var, prior_var)
    D = phi.shape[-1]
    # thesis 3.1: V_N = s2 (s2/t2 I + X^T X)^-1, w_N = V_N X^T y / s2
    V = noise_var * torch.linalg.inv(noise_var / prior_var * torch.eye(D, dtype=f64) + phi.T @ phi)
    w = V @ phi.T @ y / noise_var
    torch.testing.assert_close(blr.posterior_mean(post), w, rtol=1e-10, atol=1e-12)
    V_post = post.noise_var * torch.cholesky_inverse(post.chol)  # V_N = s2 A^-1
    torch.testing.assert_close(V_post, V, rtol=1e-10, atol=1e-12)
    xs = torch.randn(5, D, dtype=f64)
    mean, var = blr.predict(post, xs)
    torch.testing.assert_close(mean, xs @ w)
    torch.testing.assert_close(var, noise_var + torch.einsum("qd,de,qe->q", xs, V, xs))
    _, var0 = blr.predict(post, xs, include_noise=False)
    torch.testing.assert_close(var0, var - noise_var)


def test_prior_when_no_data():
    phi, y = _data(N=0)
    post = blr.fit_posterior(phi, y, 0.5, 3.0)
    xs = torch.randn(4, phi.shape[-1], dtype=f64)
    mean, var = blr.predict(post, xs, include_noise=False)
    assert torch.all(mean == 0)
    torch.testing.assert_close(var, 3.0 * (xs**2).sum(-1))


def test_cholesky_rank_one_update_equals_refactorisation():
    g = torch.Generator().manual_seed(1)
    a = torch.randn(6, 30, 30, generator=g, dtype=f64)
    A = a @ a.transpose(-1, -2) + 30 * torch.eye(30, dtype=f64)
    x = torch.randn(6, 30, generator=g, dtype=f64) * 3
    new = blr.cholesky_rank_one_update(torch.linalg.cholesky(A), x)
    ref = torch.linalg.cholesky(A + x.unsqueeze(-1) * x.unsqueeze(-2))
    torch.testing.assert_close(new, ref, rtol=1e-11, atol=1e-11)


def test_sequential_updates_equal_batch_refit_2000_points():
    phi, y = _data(N=2000, D=50, M=1, seed=3)
    post = blr.fit_posterior(phi[:0], y[:0], 0.1, 1.0)
    for i in range(2000):
        post = blr.update(post, phi[i], y[i])
    ref = blr.fit_posterior(phi, y, 0.1, 1.0)
    rel = lambda a, b: float((a - b).abs().max() / b.abs().max())  # noqa: E731
    assert rel(post.chol, ref.chol) <= 1e-9
    assert rel(blr.posterior_mean(post), blr.posterior_mean(ref)) <= 1e-9
    assert rel(post.gram, ref.gram) <= 1e-9
    assert float(post.count) == 2000
    torch.testing.assert_close(post.y_t_y, ref.y_t_y)
    repaired = blr.refactorize(post)
    assert rel(repaired.chol, ref.chol) <= 1e-12


def test_batched_update_equals_per_item():
    phi, y = _data(N=10, D=8, M=2, batch=(3, 4))
    post = blr.fit_posterior(phi, y, torch.full((3, 4), 0.2, dtype=f64), 1.5)
    new_phi = torch.randn(3, 4, 8, dtype=f64)
    new_y = torch.randn(3, 4, 2, dtype=f64)
    batched = blr.update(post, new_phi, new_y)
    xs = torch.randn(3, 4, 5, 8, dtype=f64)
    mb, vb = blr.predict(batched, xs)
    for i in range(3):
        for j in range(4):
            single = blr.fit_posterior(phi[i, j], y[i, j], 0.2, 1.5)
            single = blr.update(single, new_phi[i, j], new_y[i, j])
            m, v = blr.predict(single, xs[i, j])
            torch.testing.assert_close(mb[i, j], m)
            torch.testing.assert_close(vb[i, j], v)
            torch.testing.assert_close(
                blr.log_marginal_likelihood(batched)[i, j], blr.log_marginal_likelihood(single)
            )


def test_log_marginal_likelihood_equals_gp_marginal_likelihood():
    phi, y = _data(N=25, D=10, M=3)
    noise_var, prior_var = 0.4, 1.7
    post = blr.fit_posterior(phi, y, noise_var, prior_var)
    K = prior_var * phi @ phi.T + noise_var * torch.eye(25, dtype=f64)
    mvn = torch.distributions.MultivariateNormal(torch.zeros(25, dtype=f64), covariance_matrix=K)
    ref = sum(mvn.log_prob(y[:, m]) for m in range(3))
    torch.testing.assert_close(blr.log_marginal_likelihood(post), ref, rtol=1e-10, atol=1e-10)


def test_log_marginal_likelihood_gradcheck():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(15, 2, generator=g, dtype=f64)
    y = torch.randn(15, 1, generator=g, dtype=f64)
    omega = torch.randn(8, 2, generator=g, dtype=f64)
    b = torch.rand(8, generator=g, dtype=f64) * 2 * math.pi

    def lml(log_ls, log_sf, log_noise):
        phi = log_sf.exp() * math.sqrt(2 / 8) * torch.cos(x @ (omega / log_ls.exp()).T + b)
        return blr.log_marginal_likelihood(blr.fit_posterior(phi, y, log_noise.exp() * 2, 1.0))

    args = (
        torch.tensor([0.1, -0.2], dtype=f64, requires_grad=True),
        torch.tensor(0.3, dtype=f64, requires_grad=True),
        torch.tensor(-1.0, dtype=f64, requires_grad=True),
    )
    assert torch.autograd.gradcheck(lml, args)


def test_cholesky_failure_retries_with_jitter_and_warns():
    A = torch.ones(5, 5, dtype=f64)  # rank one: PSD, not PD
    with pytest.warns(blr.NumericalWarning, match="jitter"):
        L = blr.safe_cholesky(A)
    assert torch.isfinite(L).all()
    with pytest.raises(ValueError, match="not positive definite"):
        blr.safe_cholesky(-torch.eye(3, dtype=f64))


@pytest.mark.parametrize(
    ("phi", "y", "noise", "prior", "match"),
    [
        (torch.zeros(5, 3, dtype=f64), torch.zeros(4, 1, dtype=f64), 1.0, 1.0, "N = 5"),
        (torch.zeros(5, 0, dtype=f64), torch.zeros(5, 1, dtype=f64), 1.0, 1.0, "D >= 1"),
        (torch.full((5, 3), math.nan, dtype=f64), torch.zeros(5, 1, dtype=f64), 1.0, 1.0, "phi"),
        (torch.zeros(5, 3, dtype=f64), torch.full((5, 1), math.inf, dtype=f64), 1.0, 1.0, "y"),
        (torch.zeros(5, 3, dtype=f64), torch.zeros(5, 1, dtype=f64), 0.0, 1.0, "noise_var"),
        (torch.zeros(5, 3, dtype=f64), torch.zeros(5, 1, dtype=f64), 1.0, -1.0, "prior_var"),
    ],
)
def test_bad_input(phi, y, noise, prior, match):
    with pytest.raises(ValueError, match=match):
        blr.fit_posterior(phi, y, noise, prior)


def test_update_shape_errors():
    phi, y = _data(N=5, D=3, M=2)
    post = blr.fit_posterior(phi, y, 1.0)
    with pytest.raises(ValueError, match="D=3"):
        blr.update(post, torch.zeros(4, dtype=f64), torch.zeros(2, dtype=f64))
    with pytest.raises(ValueError, match="M=2"):
        blr.update(post, torch.zeros(3, dtype=f64), torch.zeros(1, dtype=f64))
