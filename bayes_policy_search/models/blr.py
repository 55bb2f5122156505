"""Bayesian linear regression on features, batched, in a functional form (thesis section 3.1).

Model: ``y = phi(x)^T w + eps``, ``w ~ N(0, prior_var I)``, ``eps ~ N(0, noise_var)``.
Writing ``ridge = noise_var / prior_var`` and the precision (up to the factor 1/noise_var)

    A = Phi^T Phi + ridge I,

the thesis's posterior (3.1) is ``V_N = noise_var A^-1`` and ``w_N = V_N Phi^T y / noise_var
= A^-1 Phi^T y``; the predictive at ``phi`` has mean ``phi^T w_N`` and variance
``noise_var (1 + phi^T A^-1 phi)`` (``phi^T V_N phi`` without the noise).

A posterior is the sufficient statistics plus the Cholesky factor ``L`` of ``A``. Every function
here is batched over any leading dimensions ``...`` (outputs, particles) and several target
columns ``M`` can share one covariance (thesis 3.1, last paragraph). Posteriors are immutable:
:func:`update` returns a new one, so a rollout never mutates the fitted model.

Shapes: ``gram (..., D, D)``, ``L (..., D, D)``, ``phi_t_y (..., D, M)``, ``y_t_y (..., M)``,
``count (...)``, ``noise_var (...)``, ``prior_var (...)``.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, replace

import torch
from torch import Tensor


class NumericalWarning(RuntimeWarning):
    """A numerical repair happened (Cholesky jitter, refactorisation)."""


@dataclass(frozen=True)
class BLRPosterior:
    """Sufficient statistics and Cholesky factor of a BLR posterior (see module docstring)."""

    gram: Tensor  # (..., D, D), Phi^T Phi (kept so drift can be repaired by refactorising)
    chol: Tensor  # (..., D, D), lower factor of A = Phi^T Phi + ridge I
    phi_t_y: Tensor  # (..., D, M)
    y_t_y: Tensor  # (..., M)
    count: Tensor  # (...,)
    noise_var: Tensor  # (...,)
    prior_var: Tensor  # (...,)

    @property
    def num_features(self) -> int:
        return self.chol.shape[-1]

    @property
    def batch_shape(self) -> torch.Size:
        return self.chol.shape[:-2]

    @property
    def ridge(self) -> Tensor:
        return self.noise_var / self.prior_var

    def to(self, *args, **kwargs) -> BLRPosterior:
        return BLRPosterior(*(getattr(self, f).to(*args, **kwargs) for f in _FIELDS))

    def state_dict(self) -> dict[str, Tensor]:
        return {f: getattr(self, f) for f in _FIELDS}

    @classmethod
    def from_state_dict(cls, d: dict[str, Tensor]) -> BLRPosterior:
        missing = [f for f in _FIELDS if f not in d]
        if missing:
            raise ValueError(f"posterior state is missing fields {missing}")
        return cls(**{f: d[f] for f in _FIELDS})


_FIELDS = ("gram", "chol", "phi_t_y", "y_t_y", "count", "noise_var", "prior_var")


def _check_finite(name: str, t: Tensor) -> None:
    if not torch.isfinite(t).all():
        n_bad = int((~torch.isfinite(t)).sum())
        raise ValueError(f"{name} contains {n_bad} non-finite values (NaN or inf); clean the data")


def _check_positive(name: str, t: Tensor) -> None:
    if not torch.isfinite(t).all() or (t <= 0).any():
        raise ValueError(f"{name} must be finite and > 0, received {t.detach().cpu().tolist()}")


def safe_cholesky(a: Tensor, *, max_tries: int = 8) -> Tensor:
    """Cholesky factor of symmetric positive-definite ``a (..., D, D)``.

    On failure, retries with jitter ``10^k * 1e-10 * mean(diag)`` (k = 0, 1, ...) added to the
    diagonal of the failing matrices and warns (:class:`NumericalWarning`); raises a
    ``ValueError`` if even the largest jitter fails (the matrix is not a precision matrix).
    """
    chol, info = torch.linalg.cholesky_ex(a)
    if not bool((info > 0).any()):
        return chol
    scale = a.diagonal(dim1=-2, dim2=-1).abs().mean(-1, keepdim=True).clamp_min(1e-300)
    eye = torch.eye(a.shape[-1], dtype=a.dtype, device=a.device)
    for k in range(max_tries):
        jitter = scale * (1e-10 * 10.0**k)
        chol, info = torch.linalg.cholesky_ex(a + jitter.unsqueeze(-1) * eye)
        if not bool((info > 0).any()):
            warnings.warn(
                f"Cholesky factorisation failed; succeeded after adding jitter "
                f"{1e-10 * 10.0**k:.0e} x mean diagonal",
                NumericalWarning,
                stacklevel=2,
            )
            return chol
    raise ValueError(
        "Cholesky factorisation failed even with jitter: the precision matrix is not positive "
        "definite (check for non-finite features or a zero/negative noise or prior variance)"
    )


def posterior_from_statistics(
    gram: Tensor,
    phi_t_y: Tensor,
    y_t_y: Tensor,
    count: Tensor | float,
    noise_var: Tensor | float,
    prior_var: Tensor | float,
) -> BLRPosterior:
    """Posterior from ``Phi^T Phi (..., D, D)``, ``Phi^T y (..., D, M)``, ``y^T y (..., M)``."""
    batch = gram.shape[:-2]
    dtype, device = gram.dtype, gram.device
    noise_var = torch.as_tensor(noise_var, dtype=dtype, device=device).expand(batch)
    prior_var = torch.as_tensor(prior_var, dtype=dtype, device=device).expand(batch)
    _check_positive("noise_var", noise_var)
    _check_positive("prior_var", prior_var)
    count = torch.as_tensor(count, dtype=dtype, device=device).expand(batch)
    eye = torch.eye(gram.shape[-1], dtype=dtype, device=device)
    a = gram + (noise_var / prior_var)[..., None, None] * eye
    return BLRPosterior(gram, safe_cholesky(a), phi_t_y, y_t_y, count, noise_var, prior_var)


def fit_posterior(
    phi: Tensor, y: Tensor, noise_var: Tensor | float, prior_var: Tensor | float = 1.0
) -> BLRPosterior:
    """Batch posterior from features ``phi (..., N, D)`` and targets ``y (..., N, M)``.

    ``N = 0`` (``phi`` of shape ``(..., 0, D)``) gives the prior.
    """
    if phi.dim() < 2:
        raise ValueError(f"phi must be (..., N, D), received shape {tuple(phi.shape)}")
    if phi.shape[-1] < 1:
        raise ValueError(f"phi must have D >= 1 features, received shape {tuple(phi.shape)}")
    if y.dim() < 2 or y.shape[-2] != phi.shape[-2]:
        raise ValueError(
            f"y must be (..., N, M) with N = {phi.shape[-2]} matching phi, received shape "
            f"{tuple(y.shape)}"
        )
    _check_finite("phi", phi)
    _check_finite("y", y)
    batch = torch.broadcast_shapes(phi.shape[:-2], y.shape[:-2])
    phi = phi.expand(*batch, *phi.shape[-2:])
    y = y.to(phi.dtype).expand(*batch, *y.shape[-2:])
    gram = phi.transpose(-1, -2) @ phi
    return posterior_from_statistics(
        gram, phi.transpose(-1, -2) @ y, y.pow(2).sum(-2), phi.shape[-2], noise_var, prior_var
    )


def posterior_mean(post: BLRPosterior) -> Tensor:
    """``w_N = A^-1 Phi^T y``: ``(..., D, M)`` (thesis 3.1)."""
    return torch.cholesky_solve(post.phi_t_y, post.chol)


def predict(
    post: BLRPosterior, phi: Tensor, *, include_noise: bool = True
) -> tuple[Tensor, Tensor]:
    """Predictive mean ``(..., Q, M)`` and variance ``(..., Q)`` at features ``phi (..., Q, D)``.

    Variance is ``noise_var (1 + phi^T A^-1 phi)`` with the noise, ``noise_var phi^T A^-1 phi``
    without it (thesis 3.1, ``sigma_N^2(x) = sigma^2 + x^T V_N x``).
    """
    if phi.shape[-1] != post.num_features:
        raise ValueError(
            f"phi must have last dimension D={post.num_features}, received {tuple(phi.shape)}"
        )
    mean = phi @ posterior_mean(post)
    z = torch.linalg.solve_triangular(post.chol, phi.transpose(-1, -2), upper=False)
    quad = z.pow(2).sum(-2)
    var = post.noise_var[..., None] * ((1.0 + quad) if include_noise else quad)
    return mean, var


def log_marginal_likelihood(post: BLRPosterior) -> Tensor:
    """``log p(y | X)`` summed over the M target columns: ``(...,)``.

    Thesis 3.1 prints the last term as ``w_N^T V_N w_N / 2``; it must be
    ``w_N^T V_N^-1 w_N / 2`` (the completed square of the Gaussian integral). With
    ``z = L^-1 Phi^T y``, ``w_N^T V_N^-1 w_N = |z|^2 / noise_var`` and
    ``log(|V_0| / |V_N|) = D log(prior_var / noise_var) + log|A|``, so per column

        -N/2 log(2 pi noise_var) - D/2 log(prior_var / noise_var) - sum(log diag L)
        - (y^T y - |z|^2) / (2 noise_var).
    """
    D = post.num_features
    M = post.phi_t_y.shape[-1]
    z = torch.linalg.solve_triangular(post.chol, post.phi_t_y, upper=False)
    logdet_half = post.chol.diagonal(dim1=-2, dim2=-1).log().sum(-1)
    fit = (post.y_t_y - z.pow(2).sum(-2)).sum(-1)
    n = post.count
    return (
        -0.5 * n * M * torch.log(2 * math.pi * post.noise_var)
        - 0.5 * D * M * torch.log(post.prior_var / post.noise_var)
        - M * logdet_half
        - fit / (2 * post.noise_var)
    )


def cholesky_rank_one_update(chol: Tensor, x: Tensor) -> Tensor:
    """Lower Cholesky factor of ``L L^T + x x^T`` in O(D^2), batched: ``chol (..., D, D)``,
    ``x (..., D)``.

    With ``v = L^-1 x``, ``L L^T + x x^T = L (I + v v^T) L^T`` and ``I + v v^T`` has the
    closed-form lower factor ``M`` with ``M_kk = sqrt(a_k / a_{k-1})`` and
    ``M_ik = v_i v_k / sqrt(a_k a_{k-1})`` (i > k), ``a_k = 1 + sum_{j<=k} v_j^2``. Hence column
    ``k`` of ``L M`` is ``M_kk L[:, k] + g_k sum_{i>k} v_i L[:, i]`` with
    ``g_k = v_k / sqrt(a_k a_{k-1})``: one triangular solve and one cumulative sum over
    columns, no Python loop over D and no refactorisation.
    """
    if x.shape[-1] != chol.shape[-1]:
        raise ValueError(f"x must be (..., D={chol.shape[-1]}), received {tuple(x.shape)}")
    v = torch.linalg.solve_triangular(chol, x.unsqueeze(-1), upper=False).squeeze(-1)
    a = 1.0 + torch.cumsum(v * v, dim=-1)
    a_prev = torch.cat([torch.ones_like(a[..., :1]), a[..., :-1]], dim=-1)
    diag = torch.sqrt(a / a_prev)
    g = v / torch.sqrt(a * a_prev)
    # suffix[:, k] = sum_{i > k} v_i L[:, i] = (row total) - (inclusive prefix sum). The work is
    # memory-bound passes over (..., D, D), so they are kept few and in place. Above the
    # diagonal the prefix sum already holds the whole row, so the result there is exactly 0.
    suffix = (chol * v.unsqueeze(-2)).cumsum_(-1)
    suffix.neg_().add_(suffix[..., -1:].neg())  # -(prefix) + total, total = -(-prefix)[-1]
    new = chol * diag.unsqueeze(-2)
    return new.addcmul_(suffix, g.unsqueeze(-2))


def update(post: BLRPosterior, phi: Tensor, y: Tensor) -> BLRPosterior:
    """Posterior after one more observation per batch item: ``phi (..., D)``, ``y (..., M)``.

    Thesis 3.3: ``Phi^T Phi <- Phi^T Phi + phi phi^T``, ``Phi^T y <- Phi^T y + phi y``; the
    Cholesky factor by :func:`cholesky_rank_one_update`.
    """
    if phi.shape[-1] != post.num_features:
        raise ValueError(f"phi must be (..., D={post.num_features}), received {tuple(phi.shape)}")
    M = post.phi_t_y.shape[-1]
    if y.shape[-1] != M:
        raise ValueError(f"y must be (..., M={M}), received shape {tuple(y.shape)}")
    return replace(
        post,
        gram=post.gram + phi.unsqueeze(-1) * phi.unsqueeze(-2),
        chol=cholesky_rank_one_update(post.chol, phi),
        phi_t_y=post.phi_t_y + phi.unsqueeze(-1) * y.unsqueeze(-2),
        y_t_y=post.y_t_y + y * y,
        count=post.count + 1,
    )


def refactorize(post: BLRPosterior) -> BLRPosterior:
    """Recompute the Cholesky factor from the statistics ``Phi^T Phi + ridge I`` (repairs the
    round-off drift of many rank-one updates)."""
    eye = torch.eye(post.num_features, dtype=post.gram.dtype, device=post.gram.device)
    return replace(post, chol=safe_cholesky(post.gram + post.ridge[..., None, None] * eye))


def temper(post: BLRPosterior, scale2: Tensor | float) -> BLRPosterior:
    """The posterior with its weight covariance times ``scale2 (...)`` and its mean kept: the
    statistics of the data seen so far divided by ``scale2`` (their noise variance times
    ``scale2``) and the prior variance times ``scale2``, so that ``A -> A / scale2`` and
    ``phi^T A^-1 phi -> scale2 phi^T A^-1 phi``, while observations from now on (:func:`update`)
    keep the noise variance ``noise_var``. Used by the held-out variance recalibration
    (:mod:`bayes_policy_search.models.calibration`); ``scale2 = 1`` returns ``post``."""
    s = torch.as_tensor(scale2, dtype=post.chol.dtype, device=post.chol.device)
    s = s.expand(post.batch_shape)
    _check_positive("scale2", s)
    if bool((s == 1).all()):
        return post
    return replace(
        post,
        gram=post.gram / s[..., None, None],
        chol=post.chol / s.sqrt()[..., None, None],
        phi_t_y=post.phi_t_y / s[..., None, None],
        y_t_y=post.y_t_y / s[..., None],
        prior_var=post.prior_var * s,
    )
