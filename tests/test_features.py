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
