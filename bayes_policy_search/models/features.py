"""Random Fourier features for shift-invariant kernels (thesis section 3.1, Rahimi & Recht).

For the squared-exponential (SE) kernel ``k(x, y) = sf^2 exp(-|(x - y) / l|^2 / 2)`` the feature map

    phi(x) = sf * sqrt(2 / D) * cos(Omega x / l + b),   Omega ~ N(0, I),  b ~ U(0, 2 pi)

satisfies ``E[phi(x) . phi(y)] = k(x, y)`` (thesis eq. psi_SE in 3.1). The thesis prints
``b ~ U(0, 1)``: that is a typo, the phases must cover a whole period or the estimator is biased
(the text a few lines above, for the generic ``z(x)``, does say ``unif(0, 2 pi)``).

A Matern-nu kernel has a multivariate Student-t spectral density with ``2 nu`` degrees of
freedom, so its frequencies are Gaussian draws divided by ``sqrt(chi2_{2nu} / (2 nu))``.

``sampling="qmc"`` (not in the thesis) draws ``(Omega, b)`` from a scrambled Sobol sequence
instead of i.i.d. (randomised quasi-Monte Carlo features, Avron et al., JMLR 2016): the
Gaussian part of ``Omega`` is the inverse normal CDF of the sequence's first ``in_dim``
coordinates and ``b`` is ``2 pi`` times its last. Each point is still marginally distributed
as the i.i.d. draw (so ``E[phi(x) . phi(y)] = k(x, y)`` holds as before), but the ``D`` points
cover the spectral density more evenly, which lowers the error of the kernel approximation at
the same ``D``. Matern kernels keep an i.i.d. chi-square scale.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

KERNELS = ("se", "matern12", "matern32", "matern52")
SAMPLINGS = ("iid", "qmc")
_MATERN_DOF = {"matern12": 1, "matern32": 3, "matern52": 5}  # 2 * nu


def _as_positive(name: str, value: float | Tensor, shape: tuple[int, ...]) -> Tensor:
    t = torch.as_tensor(value, dtype=torch.float64)
    if not torch.isfinite(t).all() or (t <= 0).any():
        raise ValueError(f"{name} must be finite and > 0, received {value!r}")
    try:
        return t.expand(shape).clone()
    except RuntimeError:
        raise ValueError(
            f"{name} must be a scalar or broadcast to shape {shape}, received shape "
            f"{tuple(t.shape)}"
        ) from None


class RandomFourierFeatures(nn.Module):
    """Random Fourier features ``phi: (..., N, in_dim) -> (..., N, D)``.

    Args:
        in_dim: input dimension.
        num_features: D, the number of random features.
        lengthscale: ARD length-scales, a scalar or ``(*batch_shape, in_dim)``.
        signal_std: signal amplitude ``sf``, a scalar or ``(*batch_shape,)``.
        kernel: ``"se"`` (thesis) or ``"matern12" | "matern32" | "matern52"``.
        batch_shape: independent feature maps (own draws and hyperparameters), e.g. ``(O,)``
            for O independent outputs. Inputs broadcast against it: ``(N, in_dim)`` gives
            ``(*batch_shape, N, D)``.
        generator: the source of the random draws; they are stored as buffers and never
            redrawn, so ``state_dict()`` round-trips and ``.to(device)`` just works.
        sampling: ``"iid"`` (thesis) or ``"qmc"``, scrambled Sobol points (module docstring);
            with ``"qmc"`` the generator draws each feature map's scrambling seed.
        dtype: dtype of draws and hyperparameters.

    Hyperparameters are stored as logs (``log_lengthscale``, ``log_signal_std``) so gradient
    steps keep them positive.
    """

    def __init__(
        self,
        in_dim: int,
        num_features: int,
        *,
        lengthscale: float | Tensor = 1.0,
        signal_std: float | Tensor = 1.0,
        kernel: str = "se",
        batch_shape: tuple[int, ...] = (),
        generator: torch.Generator | None = None,
        dtype: torch.dtype = torch.float64,
        sampling: str = "iid",
    ) -> None:
        super().__init__()
        if int(in_dim) < 1:
            raise ValueError(f"in_dim must be >= 1, received {in_dim}")
        if int(num_features) < 1:
            raise ValueError(f"num_features (D) must be >= 1, received {num_features}")
        if kernel not in KERNELS:
            raise ValueError(f"kernel must be one of {KERNELS}, received {kernel!r}")
        if sampling not in SAMPLINGS:
            raise ValueError(f"sampling must be one of {SAMPLINGS}, received {sampling!r}")
        batch_shape = tuple(int(b) for b in batch_shape)
        self.in_dim = int(in_dim)
        self.num_features = int(num_features)
        self.kernel = kernel
        self.sampling = sampling
        self.batch_shape = batch_shape
        if generator is None:
            generator = torch.Generator().manual_seed(0)

        omega, phase = self._draw(generator)
        self.register_buffer("omega", omega.to(dtype))
        self.register_buffer("phase", phase.to(dtype))

        ls = _as_positive("lengthscale", lengthscale, (*batch_shape, self.in_dim))
        sf = _as_positive("signal_std", signal_std, batch_shape)
        self.log_lengthscale = nn.Parameter(ls.log().to(dtype))
        self.log_signal_std = nn.Parameter(sf.log().to(dtype))

    def _draw(self, generator: torch.Generator) -> tuple[Tensor, Tensor]:
        """Fresh ``(Omega (*batch_shape, D, in_dim), b (*batch_shape, D))`` from ``generator``."""
        D, d, batch_shape = self.num_features, self.in_dim, self.batch_shape
        if self.sampling == "qmc":
            omega, phase = _sobol_draws(batch_shape, D, d, generator)
        else:
            omega = torch.randn(*batch_shape, D, d, generator=generator, dtype=torch.float64)
        if self.kernel != "se":
            dof = _MATERN_DOF[self.kernel]
            # chi2 with an integer number of degrees of freedom: a sum of squared normals.
            chi2 = torch.randn(*batch_shape, D, dof, generator=generator, dtype=torch.float64)
            omega = omega / torch.sqrt(chi2.pow(2).sum(-1, keepdim=True) / dof)
        if self.sampling == "iid":
            phase = (
                2.0
                * math.pi
                * torch.rand(*batch_shape, D, generator=generator, dtype=torch.float64)
            )
        return omega, phase

    @torch.no_grad()
    def redraw_(self, generator: torch.Generator) -> None:
        """Replace ``Omega`` and ``b`` by fresh draws from ``generator`` (in place), keeping
        the kernel, its hyperparameters and the sampling scheme."""
        omega, phase = self._draw(generator)
        self.omega.copy_(omega)
        self.phase.copy_(phase)

    @property
    def lengthscale(self) -> Tensor:
        return self.log_lengthscale.exp()

    @property
    def signal_std(self) -> Tensor:
        return self.log_signal_std.exp()

    def scaled_frequencies(self) -> Tensor:
        """``Omega / l``: ``(*batch_shape, D, in_dim)``; with it, phi(x) is one matmul."""
        return self.omega / self.lengthscale.unsqueeze(-2)

    def forward(self, x: Tensor) -> Tensor:
        """``x: (..., N, in_dim) -> phi: (..., N, D)``, leading dims broadcast with batch_shape."""
        if x.shape[-1] != self.in_dim:
            raise ValueError(
                f"x must have last dimension in_dim={self.in_dim}, received shape {tuple(x.shape)}"
            )
        if x.dim() < 2:
            raise ValueError(f"x must be (..., N, in_dim), received shape {tuple(x.shape)}")
        proj = x.to(self.omega.dtype) @ self.scaled_frequencies().transpose(-1, -2)
        amp = self.signal_std * math.sqrt(2.0 / self.num_features)
        return amp[..., None, None] * torch.cos(proj + self.phase.unsqueeze(-2))

    def kernel_exact(self, x: Tensor, y: Tensor) -> Tensor:
        """The kernel the features approximate, ``(..., N, M)``; for tests and diagnostics."""
        ls = self.lengthscale.unsqueeze(-2)
        diff = (x.unsqueeze(-2) - y.unsqueeze(-3)) / ls.unsqueeze(-2)
        r2 = diff.pow(2).sum(-1)
        sf2 = self.signal_std.pow(2)[..., None, None]
        if self.kernel == "se":
            return sf2 * torch.exp(-0.5 * r2)
        r = torch.sqrt(r2.clamp_min(1e-300))
        if self.kernel == "matern12":
            return sf2 * torch.exp(-r)
        if self.kernel == "matern32":
            s = math.sqrt(3.0) * r
            return sf2 * (1 + s) * torch.exp(-s)
        s = math.sqrt(5.0) * r
        return sf2 * (1 + s + s * s / 3.0) * torch.exp(-s)

    def extra_repr(self) -> str:
        return (
            f"in_dim={self.in_dim}, num_features={self.num_features}, kernel={self.kernel!r}, "
            f"batch_shape={self.batch_shape}, sampling={self.sampling!r}"
        )


def _sobol_draws(
    batch_shape: tuple[int, ...], D: int, d: int, generator: torch.Generator
) -> tuple[Tensor, Tensor]:
    """``Omega ~ N(0, I)`` ``(*batch_shape, D, d)`` and ``b ~ U(0, 2 pi)`` ``(*batch_shape, D)``
    from the first ``D`` points of a scrambled Sobol sequence in ``d + 1`` dimensions, one
    independently scrambled sequence per feature map of the batch."""
    maps = math.prod(batch_shape)
    seeds = torch.randint(0, 2**62, (maps,), generator=generator)
    points = torch.stack(
        [
            torch.quasirandom.SobolEngine(d + 1, scramble=True, seed=int(s)).draw(
                D, dtype=torch.float64
            )
            for s in seeds
        ]
    )  # (maps, D, d + 1) in [0, 1)
    # the inverse CDF is infinite at 0; a scrambled point there has probability 0, but keep
    # it finite anyway
    u = points[..., :d].clamp(1e-12, 1.0 - 1e-12)
    omega = torch.special.ndtri(u).reshape(*batch_shape, D, d)
    phase = (2.0 * math.pi * points[..., d]).reshape(*batch_shape, D)
    return omega, phase
