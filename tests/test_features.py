from __future__ import annotations

import pytest
import torch

from bayes_policy_search.models.features import RandomFourierFeatures


def _kernel_error(kernel: str, D: int, seeds: range) -> float:
    g = torch.Generator().manual_seed(123)
    x = torch.randn(25, 3, generator=g, dtype=torch.float64)
    errs = []
    for s in seeds:
        f = RandomFourierFeatures(
            3,
            D,
            lengthscale=torch.tensor([0.7, 1.3, 2.0]),
            signal_std=1.5,
            kernel=kernel,
            generator=torch.Generator().manual_seed(s),
        )
        with torch.no_grad():
            phi = f(x)
            errs.append((phi @ phi.T - f.kernel_exact(x, x)).abs().mean())
    return float(torch.stack(errs).mean())


@pytest.mark.parametrize("kernel", ["se", "matern52"])
def test_features_approach_kernel_like_inverse_sqrt_d(kernel):
    e_small = _kernel_error(kernel, 64, range(8))
    e_large = _kernel_error(kernel, 4096, range(8))
    # 64x more features: error should shrink ~8x (Monte Carlo rate 1/sqrt(D)).
    ratio = e_small / e_large
    assert 5.0 < ratio < 13.0, ratio
    assert e_large < 0.03 * 1.5**2


def test_phases_cover_full_period_and_draws_are_buffers():
    f = RandomFourierFeatures(2, 5000, generator=torch.Generator().manual_seed(0))
    assert f.phase.min() >= 0 and f.phase.max() <= 2 * torch.pi
    assert f.phase.max() > 6.0  # U(0, 2 pi), not the thesis's typo U(0, 1)
    names = dict(f.named_buffers())
    assert set(names) == {"omega", "phase"}
    g = RandomFourierFeatures(2, 5000, generator=torch.Generator().manual_seed(1))
    g.load_state_dict(f.state_dict())
    x = torch.randn(4, 2, dtype=torch.float64)
    assert torch.equal(f(x), g(x))


def test_batch_shape_broadcasts_and_matches_single_maps():
    gen = torch.Generator().manual_seed(0)
    f = RandomFourierFeatures(
        3,
        16,
        batch_shape=(4,),
        generator=gen,
        lengthscale=torch.rand(4, 3, dtype=torch.float64) + 0.5,
    )
    x = torch.randn(7, 3, dtype=torch.float64)
    out = f(x)
    assert out.shape == (4, 7, 16)
    for o in range(4):
        ref = (
            f.signal_std[o]
            * (2 / 16) ** 0.5
            * torch.cos(x @ (f.omega[o] / f.lengthscale[o]).T + f.phase[o])
        )
        torch.testing.assert_close(out[o], ref)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"in_dim": 0, "num_features": 5}, "in_dim"),
        ({"in_dim": 2, "num_features": 0}, "num_features"),
        ({"in_dim": 2, "num_features": 5, "lengthscale": -1.0}, "lengthscale"),
        ({"in_dim": 2, "num_features": 5, "signal_std": 0.0}, "signal_std"),
        ({"in_dim": 2, "num_features": 5, "lengthscale": torch.ones(3)}, "lengthscale"),
        ({"in_dim": 2, "num_features": 5, "kernel": "rbf"}, "kernel"),
    ],
)
def test_bad_constructor_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        RandomFourierFeatures(**kwargs)


def test_wrong_input_shape():
    f = RandomFourierFeatures(2, 5)
    with pytest.raises(ValueError, match="in_dim=2"):
        f(torch.zeros(4, 3, dtype=torch.float64))


def _kernel_error_sampling(kernel: str, D: int, sampling: str, seeds: range) -> float:
    g = torch.Generator().manual_seed(7)
    x = torch.randn(40, 4, generator=g, dtype=torch.float64)
    errs = []
    for s in seeds:
        f = RandomFourierFeatures(
            4, D, lengthscale=1.5, kernel=kernel, sampling=sampling,
            generator=torch.Generator().manual_seed(s),
        )  # fmt: skip
        with torch.no_grad():
            phi = f(x)
            k = f.kernel_exact(x, x)
            errs.append((phi @ phi.T - k).norm() / k.norm())
    return float(torch.stack(errs).mean())


# measured ratios qmc / iid of the mean relative error: se 0.80 (D = 50) and 0.60 (D = 200);
# matern52 0.90 and 0.72, less because its chi-square scale stays i.i.d.
@pytest.mark.parametrize(("kernel", "bound"), [("se", 0.85), ("matern52", 0.95)])
def test_qmc_features_approximate_the_kernel_better_than_iid_at_the_same_d(kernel, bound):
    for D in (50, 200):
        e_iid = _kernel_error_sampling(kernel, D, "iid", range(10))
        e_qmc = _kernel_error_sampling(kernel, D, "qmc", range(10))
        assert e_qmc < bound * e_iid, (D, e_qmc, e_iid)


def test_qmc_features_are_unbiased_and_have_the_iid_marginals():
    # averaged over independent scramblings, phi(x) . phi(y) is the kernel (as for iid draws)
    x = torch.randn(6, 2, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    mean_k = torch.zeros(6, 6, dtype=torch.float64)
    for s in range(400):
        f = RandomFourierFeatures(
            2, 8, lengthscale=0.8, sampling="qmc", generator=torch.Generator().manual_seed(s)
        )
        with torch.no_grad():
            phi = f(x)
        mean_k += phi @ phi.T / 400
    torch.testing.assert_close(mean_k, f.kernel_exact(x, x), atol=0.03, rtol=0)
    # one long sequence: standard normal frequencies, phases uniform on (0, 2 pi)
    f = RandomFourierFeatures(3, 4096, sampling="qmc", batch_shape=(2,))
    assert torch.isfinite(f.omega).all()
    torch.testing.assert_close(
        f.omega.mean((0, 1)), torch.zeros(3, dtype=torch.float64), atol=0.01, rtol=0
    )
    torch.testing.assert_close(
        f.omega.std((0, 1)), torch.ones(3, dtype=torch.float64), atol=0.01, rtol=0
    )
    assert f.phase.min() >= 0 and f.phase.max() < 2 * torch.pi
    assert abs(float(f.phase.mean()) - torch.pi) < 0.01
    assert not torch.equal(f.omega[0], f.omega[1])  # each map scrambled on its own


def test_iid_sampling_is_the_default_and_unknown_sampling_is_an_error():
    a = RandomFourierFeatures(2, 5, generator=torch.Generator().manual_seed(4))
    b = RandomFourierFeatures(2, 5, sampling="iid", generator=torch.Generator().manual_seed(4))
    assert torch.equal(a.omega, b.omega) and torch.equal(a.phase, b.phase)
    with pytest.raises(ValueError, match="sampling must be one of"):
        RandomFourierFeatures(2, 5, sampling="sobol")
