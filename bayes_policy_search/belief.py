"""Per-particle posteriors for imagined rollouts, and their embedding (thesis section 3.3).

Every Monte Carlo particle of a rollout carries its own posterior over the weights of each
regressor (its "information state" ``x`` in thesis eq. 3.3) and updates it with the transition
it has just imagined (``BayesUpdate``). All particles start from the fitted posterior, with
precision ``A_0``. After ``t`` updates with features ``phi_j`` the inverse precision is, by
repeated Sherman-Morrison,

    A_t^-1 = A_0^-1 - sum_j u_j u_j^T,   u_j = A_{j-1}^-1 phi_j / sqrt(1 + phi_j^T A_{j-1}^-1 phi_j)

so ``A_t^-1 phi = A_0^-1 phi - U_t (U_t^T phi)``: one GEMM against the shared ``A_0^-1`` plus
O(t D) per particle, and no D x D matrix per particle (memory O(H D) per particle). The mean
follows the recursive least-squares form of the same update,
``w_t = w_{t-1} + A_{t-1}^-1 phi (y - phi^T w_{t-1}) / (1 + phi^T A_{t-1}^-1 phi)``. This is
algebraically the posterior that :func:`bayes_policy_search.models.blr.update` computes with a
Cholesky factor; tests check the two agree.

A :class:`TrackedPosterior` is rollout-local state: it is created from a fitted regressor and
mutated in place step by step (into preallocated buffers, for speed); the regressor itself is
never touched.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from bayes_policy_search.models.regressor import BLRRegressor


class TrackedPosterior:
    """Posteriors of one regressor for ``B`` particles, tracked through a rollout.

    Shapes: ``G`` groups, ``D`` features, ``M`` targets per group (see
    :class:`~bayes_policy_search.models.regressor.BLRRegressor`).

    Args:
        model: a fitted regressor; its posterior is the common starting point.
        batch: B, the number of particles (e.g. ``C * P``).
        capacity: the most updates this state will take (the horizon); ``None`` grows the
            history as needed (slower; for the agent's belief in a real episode).
        track: if False, :meth:`observe` is a no-op (the thesis's "sans hyperstate" ablation).
    """

    def __init__(
        self,
        model: BLRRegressor,
        batch: int,
        *,
        capacity: int | None,
        track: bool = True,
        dtype: torch.dtype = torch.float64,
        device: torch.device | str = "cpu",
    ) -> None:
        post = model._require_posterior()
        self.model = model
        self.batch = int(batch)
        self.track = bool(track)
        self.dtype, self.device = dtype, torch.device(device)
        kw = {"dtype": dtype, "device": self.device}
        G, D = model.num_groups, model.num_features
        self.num_groups, self.num_features = G, D
        self.a0_inv = torch.cholesky_inverse(post.chol).to(**kw)  # (G, D, D)
        w0 = torch.cholesky_solve(post.phi_t_y, post.chol).to(**kw)  # (G, D, M)
        self.w0 = w0
        self.w = w0.unsqueeze(1).expand(G, self.batch, *w0.shape[1:]).clone()  # (G, B, D, M)
        self.noise_var = post.noise_var.to(**kw)  # (G,)
        self.trace0 = self.a0_inv.diagonal(dim1=-2, dim2=-1).sum(-1)  # (G,)
        # features, precomputed in the rollout dtype
        feats = model.features
        self.freq_t = feats.scaled_frequencies().detach().to(**kw).transpose(-1, -2)  # (G, in, D)
        self.phase = feats.phase.to(**kw).unsqueeze(1)  # (G, 1, D)
        self.amp = (feats.signal_std.detach() * math.sqrt(2.0 / D)).to(**kw)[:, None, None]
        self.x_mean = model.x_mean.to(**kw)
        self.x_std = model.x_std.to(**kw)
        self.capacity = capacity
        cap = capacity if capacity is not None else 0
        # history u_j stored D-major, (G, B, D, t): the products below are then (1 x D)(D x t)
        # and (D x t)(t x 1) batched matmuls, which run far faster than the t-major layout
        self.U = torch.zeros(G, self.batch, D, cap, **kw)
        self.steps = 0
        self.cov_directions: Tensor | None = None  # (G, D, K), set by BeliefEmbedding
        self.cov_acc: Tensor | None = None  # (G, B, K): sum_j (r_k^T u_j)^2

    # ------------------------------------------------------------------ per step
    def features(self, x: Tensor) -> Tensor:
        """Raw inputs ``x (B, in_dim) -> phi (G, B, D)`` (normalisation included)."""
        xn = (x - self.x_mean) / self.x_std
        return self.amp * torch.cos(xn @ self.freq_t + self.phase)

    def predict(self, phi: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Predictive at ``phi (G, B, D)`` under each particle's current posterior.

        Returns ``mean (G, B, M)``, ``quad (G, B)`` = ``phi^T A_t^-1 phi`` and
        ``g (G, B, D)`` = ``A_t^-1 phi`` (needed by :meth:`observe`). The predictive variance of
        the normalised targets is ``noise_var (1 + quad)``.
        """
        g = phi @ self.a0_inv  # A_0^-1 symmetric: (G, B, D)
        if self.steps > 0:
            # A_t^-1 phi = A_0^-1 phi - U (U^T phi)
            U = self.U[..., : self.steps]  # (G, B, D, t)
            coef = phi.unsqueeze(-2) @ U  # (G, B, 1, t)
            g = g - (U @ coef.transpose(-1, -2)).squeeze(-1)
        quad = (g * phi).sum(-1).clamp_min(0.0)
        mean = (phi.unsqueeze(-1) * self.w).sum(-2)  # (G, B, M)
        return mean, quad, g

    def sample(self, mean: Tensor, quad: Tensor, eps: Tensor) -> Tensor:
        """``y = mean + sqrt(noise_var (1 + quad)) eps``: ``(G, B, M)`` normalised targets."""
        std = torch.sqrt(self.noise_var[:, None] * (1.0 + quad))
        return mean + std.unsqueeze(-1) * eps

    def observe(self, g: Tensor, quad: Tensor, mean: Tensor, y: Tensor) -> None:
        """BayesUpdate (thesis eq. 3.3) with the observation ``y (G, B, M)`` at the features
        whose ``predict`` gave ``g``, ``quad``, ``mean``: rank-one (Sherman-Morrison) update."""
        if not self.track:
            return
        denom = 1.0 + quad  # (G, B)
        self.w = self.w + (g / denom.unsqueeze(-1)).unsqueeze(-1) * (y - mean).unsqueeze(-2)
        u = g / denom.sqrt().unsqueeze(-1)
        if self.capacity is None:
            self.U = torch.cat([self.U, u.unsqueeze(-1)], dim=-1)
        else:
            if self.steps >= self.capacity:
                raise RuntimeError(
                    f"TrackedPosterior capacity {self.capacity} exceeded; pass a larger capacity"
                )
            self.U[..., self.steps] = u
        if self.cov_directions is not None:
            self.cov_acc = self.cov_acc + (u @ self.cov_directions).pow(2)
        self.steps += 1

    def track_covariance_along(self, directions: Tensor) -> None:
        """Accumulate ``sum_j (r_k^T u_j)^2`` for directions ``r (G, D, K)`` at each update."""
        if self.steps > 0:
            raise RuntimeError("set the covariance directions before the first update")
        self.cov_directions = directions.to(dtype=self.dtype, device=self.device)
        K = directions.shape[-1]
        self.cov_acc = torch.zeros(
            self.num_groups, self.batch, K, dtype=self.dtype, device=self.device
        )

    # ------------------------------------------------------------------ summaries
    def mean_change(self) -> Tensor:
        """``w_t - w_0`` flattened per particle: ``(B, G * D * M)``."""
        dw = self.w - self.w0.unsqueeze(1)
        return dw.permute(1, 0, 2, 3).reshape(self.batch, -1)

    def covariance_reduction(self) -> Tensor:
        """``r_k^T (A_0^-1 - A_t^-1) r_k / tr(A_0^-1)`` along the directions of
        :meth:`track_covariance_along`: ``(B, G * K)``, zero before any update."""
        if self.cov_acc is None:
            raise RuntimeError("call track_covariance_along(directions) first")
        red = self.cov_acc / self.trace0[:, None, None]
        return red.permute(1, 0, 2).reshape(self.batch, -1)


class BeliefEmbedding:
    """A fixed random projection of the particles' posterior statistics (thesis 3.3, last
    paragraph): ``e = tanh(P_w vec(w_t - w_0) + P_c c_t)``, ``K`` dims, bounded in (-1, 1).

    ``c_t`` are normalised reductions of the posterior covariance along random directions
    (:meth:`TrackedPosterior.covariance_reduction`). Both statistics are zero for the fitted
    posterior itself, so the embedding of "nothing new learned" is 0, whichever epoch.
    The projections are Gaussian, drawn once from ``generator``, scaled so each pre-activation
    has unit variance for unit-variance statistics.

    Args:
        models: the regressors whose posteriors are embedded, in order.
        dim: K.
    """

    def __init__(
        self,
        models: list[BLRRegressor],
        dim: int,
        generator: torch.Generator,
        *,
        dtype: torch.dtype = torch.float64,
        device: torch.device | str = "cpu",
    ) -> None:
        if int(dim) < 1:
            raise ValueError(f"belief embedding dim K must be >= 1, received {dim}")
        self.dim = int(dim)
        self.mean_proj: list[Tensor] = []
        self.cov_dirs: list[Tensor] = []
        self.cov_proj: list[Tensor] = []
        n_stats = sum(m.num_groups * m.num_features * m.targets_per_group for m in models)
        n_cov = sum(m.num_groups for m in models) * self.dim
        for m in models:
            G, D, M = m.num_groups, m.num_features, m.targets_per_group
            pw = torch.randn(G * D * M, self.dim, generator=generator, dtype=torch.float64)
            self.mean_proj.append((pw / math.sqrt(n_stats)).to(dtype=dtype, device=device))
            dirs = torch.randn(G, D, self.dim, generator=generator, dtype=torch.float64)
            self.cov_dirs.append(dirs.to(dtype=dtype, device=device))
            pc = torch.randn(G * self.dim, self.dim, generator=generator, dtype=torch.float64)
            self.cov_proj.append((pc * math.sqrt(self.dim / n_cov)).to(dtype=dtype, device=device))

    def __call__(self, beliefs: list[TrackedPosterior]) -> Tensor:
        """``(B, K)`` embeddings of the particles' beliefs."""
        if len(beliefs) != len(self.mean_proj):
            raise ValueError(
                f"expected {len(self.mean_proj)} beliefs (one per model), received {len(beliefs)}"
            )
        pre = 0.0
        for b, pw, dirs, pc in zip(beliefs, self.mean_proj, self.cov_dirs, self.cov_proj):
            if b.cov_directions is None:
                b.track_covariance_along(dirs)
            pre = pre + b.mean_change() @ pw.to(b.dtype)
            if b.steps > 0:
                pre = pre + b.covariance_reduction() @ pc.to(b.dtype)
        return torch.tanh(pre)
