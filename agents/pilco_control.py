"""PILCO's controller and cost: an RBF network squashed by a sine into the action box, with
moment matching of a Gaussian state through both, and the saturating cost in closed form.

References as in :mod:`agents.pilco_gp` (PILCO eq. N: Deisenroth & Rasmussen 2011; thesis:
Deisenroth 2010). Dimension names: B a batch of Gaussian states (or particles), S state dim,
A action dim, M basis functions.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

from agents.pilco_gp import se_kernel, se_moment_match

__all__ = [
    "RBFController",
    "expected_saturating_cost",
    "saturating_cost",
    "sin_squash_moments",
]

POLICY_NOISE_VAR = 0.01
"""Noise variance of the controller's pseudo-training targets (unit signal variance): the
signal-to-noise ratio of 10 of PILCO's RBF policy, which keeps its Gram matrix well conditioned."""


def sin_squash_moments(m: Tensor, S: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Exact moments of ``sin(u)``, ``u ~ N(m, S)`` (Deisenroth thesis, appendix on
    trigonometric integrals; pilco-matlab ``gSin``).

    ``E[sin u_a] = exp(-S_aa / 2) sin m_a``;
    ``E[sin u_a sin u_b] = (exp(-(S_aa + S_bb - 2 S_ab) / 2) cos(m_a - m_b)
    - exp(-(S_aa + S_bb + 2 S_ab) / 2) cos(m_a + m_b)) / 2``;
    ``cov[u, sin u_b] = S_:b exp(-S_bb / 2) cos m_b`` (Stein's lemma).

    Args:
        m: (B, A); S: (B, A, A).
    Returns:
        mean (B, A), covariance (B, A, A), the gain ``g`` (B, A) with
        ``cov[u, sin u] = S diag(g)``; for any ``z`` jointly Gaussian with ``u``,
        ``cov[z, sin u] = cov[z, u] diag(g)`` (Stein's lemma again).
    """
    d = torch.diagonal(S, dim1=-2, dim2=-1)  # (B, A)
    mean = torch.exp(-d / 2) * torch.sin(m)
    dsum = d[:, :, None] + d[:, None, :]
    e_minus = torch.exp(-(dsum - 2 * S) / 2) * torch.cos(m[:, :, None] - m[:, None, :])
    e_plus = torch.exp(-(dsum + 2 * S) / 2) * torch.cos(m[:, :, None] + m[:, None, :])
    cov = 0.5 * (e_minus - e_plus) - mean[:, :, None] * mean[:, None, :]
    cov = 0.5 * (cov + cov.transpose(-1, -2))
    gain = torch.exp(-d / 2) * torch.cos(m)
    return mean, cov, gain


def saturating_cost(x: Tensor, target: Tensor, weights: Tensor, width: float) -> Tensor:
    """``c(x) = 1 - exp(-|W (x - x*)|^2 / (2 w^2))`` with diagonal W (PILCO eq. 24).

    Args:
        x: (..., S); target: (S,); weights: (S,) the diagonal of W; width: w.
    Returns:
        (...,) costs in [0, 1].
    """
    d = (x - target) * weights / width
    return 1.0 - torch.exp(-0.5 * (d * d).sum(-1))


def expected_saturating_cost(
    m: Tensor, S: Tensor, target: Tensor, weights: Tensor, width: float
) -> Tensor:
    """``E[c(x)]`` for ``x ~ N(m, S)`` in closed form (PILCO eq. 25):
    with ``T = W^T W / w^2`` and ``U = W / w``,
    ``E[c] = 1 - |I + U S U|^-1/2 exp(-(m - x*)^T U (I + U S U)^-1 U (m - x*) / 2)``
    (the symmetric form of ``|I + S T|^-1/2 exp(-d^T T (I + S T)^-1 d / 2)``, valid for
    zero weights).

    Args:
        m: (B, S); S: (B, S, S); target: (S,); weights: (S,); width: w.
    Returns:
        (B,) expected costs.
    """
    u = weights / width  # (S,)
    Sdim = m.shape[-1]
    R = torch.eye(Sdim, dtype=m.dtype, device=m.device) + u[:, None] * S * u[None, :]
    L = torch.linalg.cholesky(R)
    d = ((m - target) * u)[..., None]  # (B, S, 1)
    quad = (d * torch.cholesky_solve(d, L)).sum((-1, -2))
    logdet = 2 * torch.log(torch.diagonal(L, dim1=-2, dim2=-1)).sum(-1)
    return 1.0 - torch.exp(-0.5 * logdet - 0.5 * quad)


class RBFController(nn.Module):
    """PILCO's nonlinear controller: a sum of M Gaussian basis functions per action dim,
    squashed by a sine into the action box (PILCO sec. 3; Deisenroth thesis ch. 3),

    ``u(x) = mid + half * sin(pi(x))``, ``pi_a(x) = sum_i beta_ai exp(-|(x - c_i) / l_a|^2 / 2)``,

    written as the posterior mean of a deterministic GP on pseudo-training inputs ``c`` (M, S)
    and targets ``t`` (M, A), ``beta_a = (K_a + 0.01 I)^-1 t_a``, so that its parameters
    (inputs, targets, log length-scales) are those PILCO optimises.

    Args:
        S, A: state and action dims; M: basis functions; action_low, action_high: (A,) box;
        centers: (M, S) initial pseudo-inputs (e.g. draws of the start-state distribution);
        lengthscales: (S,) initial length-scales; generator: draws the initial targets
        ``t ~ N(0, 0.1^2)``.
    """

    def __init__(
        self,
        S: int,
        A: int,
        M: int,
        action_low: Sequence[float] | Tensor,
        action_high: Sequence[float] | Tensor,
        *,
        centers: Tensor | None = None,
        lengthscales: Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__()
        low = torch.as_tensor(action_low, dtype=torch.float64).reshape(-1)
        high = torch.as_tensor(action_high, dtype=torch.float64).reshape(-1)
        if low.shape != (A,) or high.shape != (A,) or not bool(torch.all(high > low)):
            raise ValueError(
                f"RBFController: action_low/action_high must be ({A},) with high > low, "
                f"received {tuple(low.shape)} and {tuple(high.shape)}"
            )
        if centers is None:
            centers = torch.randn(M, S, generator=generator, dtype=torch.float64)
        if centers.shape != (M, S):
            raise ValueError(
                f"RBFController: centers must be ({M}, {S}), received {tuple(centers.shape)}"
            )
        if lengthscales is None:
            lengthscales = torch.ones(S, dtype=torch.float64)
        self.register_buffer("action_mid", (high + low) / 2)
        self.register_buffer("action_half", (high - low) / 2)
        self.centers = nn.Parameter(centers.detach().clone().double())
        self.targets = nn.Parameter(
            0.1 * torch.randn(M, A, generator=generator, dtype=torch.float64)
        )
        self.log_ls = nn.Parameter(
            torch.log(lengthscales.detach().double()).reshape(1, S).repeat(A, 1)
        )

    @property
    def state_dim(self) -> int:
        return self.centers.shape[1]

    @property
    def action_dim(self) -> int:
        return self.targets.shape[1]

    def _beta(self) -> tuple[Tensor, Tensor, Tensor]:
        """(lengthscales (A, S), unit signal variances (A,), beta (A, M))."""
        ls = torch.exp(self.log_ls)
        sf2 = torch.ones(self.action_dim, dtype=ls.dtype, device=ls.device)
        K = se_kernel(self.centers, self.centers, ls, sf2)
        eye = torch.eye(K.shape[-1], dtype=K.dtype, device=K.device)
        L = torch.linalg.cholesky(K + POLICY_NOISE_VAR * eye)
        beta = torch.cholesky_solve(self.targets.T[:, :, None], L)[..., 0]  # PILCO eq. 7
        return ls, sf2, beta

    def unsquashed(self, x: Tensor) -> Tensor:
        """``pi(x)``: x (..., S) -> (..., A), before the sine."""
        ls, sf2, beta = self._beta()
        flat = x.reshape(-1, self.state_dim).to(beta.dtype)
        k = se_kernel(flat, self.centers, ls, sf2)  # (A, n, M)
        out = (k * beta[:, None, :]).sum(-1).T
        return out.reshape(*x.shape[:-1], self.action_dim)

    def forward(self, x: Tensor) -> Tensor:
        """Actions ``u(x)`` in the box: x (..., S) -> (..., A)."""
        return self.action_mid + self.action_half * torch.sin(self.unsquashed(x))

    def moment_match(self, m: Tensor, S: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Moments of ``u(x)``, ``x ~ N(m, S)``: the RBF part exactly (PILCO eqs. 14-22 without
        the model-uncertainty term), then the sine with the RBF output taken Gaussian
        (:func:`sin_squash_moments`), as PILCO does.

        Args:
            m: (B, S); S: (B, S, S).
        Returns:
            mean (B, A), covariance (B, A, A), ``cov[x, u]`` (B, S, A).
        """
        ls, sf2, beta = self._beta()
        mp, Sp, Cp = se_moment_match(m, S, self.centers, beta, ls, sf2)  # pi(x) moments
        ms, Ss, gain = sin_squash_moments(mp, Sp)
        mean = self.action_mid + self.action_half * ms
        cov = self.action_half[:, None] * Ss * self.action_half[None, :]
        cross = Cp * (gain * self.action_half)[:, None, :]  # cov[x, u] = cov[x, pi] diag(g half)
        return mean, cov, cross
