"""Per-particle posteriors for imagined rollouts, and their embedding (thesis section 3.3).

Every Monte Carlo particle of a rollout carries its own posterior over the weights of each
regressor (its "information state" ``x`` in thesis eq. 3.3) and updates it with the transition
it has just imagined (``BayesUpdate``). All particles start from the fitted posterior, with
precision ``A_0 = L_0 L_0^T``.

**Rollouts** (:class:`TrackedPosterior`) work in whitened coordinates ``psi = L_0^-1 phi``, in
which the fitted precision is the identity. After ``t`` updates with ``psi_1 .. psi_t`` the
inverse precision is, by repeated rank-one (Sherman-Morrison) updates,

    (I + sum_j psi_j psi_j^T)^-1 = I - U_t U_t^T,   u_j = g_j / sqrt(1 + psi_j^T g_j),
    g_j = (I - U_{j-1} U_{j-1}^T) psi_j,

so for a new ``psi``: ``phi^T A_t^-1 phi = psi^T g`` with ``g = psi - U_t (U_t^T psi)``, and the
whitened mean ``v = L_0^T w`` follows the recursive least-squares form of the same update,
``v_t = v_{t-1} + u_t (y_t - psi_t^T v_{t-1}) / sqrt(1 + psi_t^T g_t)``. Per particle and step
this is one GEMM against the shared ``L_0^-1`` plus O(t D) for the two products with the
history, and no D x D matrix per particle (memory O(H D) per particle). It is algebraically the
posterior that :func:`bayes_policy_search.models.blr.update` computes with a Cholesky factor
(thesis 3.3); tests check the two against each other and against a refit.

Whitening is what makes this usable: the same recursion run on ``A_0^-1`` itself, whose
entries reach ``1 / ridge``, lost positive definiteness within 20 steps in float32 and
disagreed in float64 on an ill-conditioned fit. (A dual form was tried too, a t x t Cholesky
factor of ``I + Psi_t^T Psi_t`` grown by one row per step; it was slower, see BENCHMARKS.md.)
In float32 even the whitened form breaks down on badly conditioned fits, so rollouts default
to float64.

**Real episodes** (:class:`DenseBelief`, one particle) keep the full Cholesky factor and use
:func:`bayes_policy_search.models.blr.update` (thesis 3.3), O(D^2) per step whatever the episode
length. Tests check both against a refit.

Both are rollout-local state built from a fitted regressor and mutated step by step; the
regressor itself is never touched.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor

from bayes_policy_search.models import blr
from bayes_policy_search.models.regressor import BLRRegressor

REFACTORIZE_EVERY = 1000
"""A real-episode belief recomputes its Cholesky factor from its statistics this often."""


class Prediction(NamedTuple):
    """What :meth:`TrackedPosterior.predict` computed, for :meth:`TrackedPosterior.observe`."""

    mean: Tensor  # (G, B, M) predictive mean of the normalised targets
    quad: Tensor  # (G, B) phi^T A_t^-1 phi; predictive variance is noise_var (1 + quad)
    psi: Tensor  # (G, B, D) whitened features
    coef: Tensor  # (G, B, D) g = (I - U_t U_t^T) psi = L_0^T A_t^-1 phi


class TrackedPosterior:
    """Posteriors of one regressor for ``B`` particles, tracked through a rollout.

    Shapes: ``G`` groups, ``D`` features, ``M`` targets per group (see
    :class:`~bayes_policy_search.models.regressor.BLRRegressor`).

    Args:
        model: a fitted regressor; its posterior is the common starting point.
        batch: B, the number of particles (e.g. ``C * P``).
        capacity: the most updates this state will take (the horizon H).
        track: if False, :meth:`observe` is a no-op (the thesis's "sans hyperstate" ablation).
    """

    def __init__(
        self,
        model: BLRRegressor,
        batch: int,
        *,
        capacity: int,
        track: bool = True,
        dtype: torch.dtype = torch.float64,
        device: torch.device | str = "cpu",
    ) -> None:
        post = model._require_posterior()
        self.batch, self.track = int(batch), bool(track)
        self.dtype, self.device = dtype, torch.device(device)
        kw = {"dtype": dtype, "device": self.device}
        G, D, M = model.num_groups, model.num_features, model.targets_per_group
        self.num_groups, self.num_features, self.num_targets = G, D, M
        chol = post.chol.detach()
        eye = torch.eye(D, dtype=chol.dtype, device=chol.device).expand(G, D, D)
        whiten = torch.linalg.solve_triangular(chol, eye, upper=False)  # L_0^-1, in float64
        self.whiten = whiten.to(**kw)  # (G, D, D)
        self.whiten_t = self.whiten.transpose(-1, -2).contiguous()
        v0 = torch.linalg.solve_triangular(chol, post.phi_t_y.detach(), upper=False)
        self.v0 = v0.to(**kw)  # (G, D, M): whitened mean L_0^T w_N = L_0^-1 Phi^T y
        self.noise_var = post.noise_var.detach().to(**kw)  # (G,)
        self.trace0 = whiten.pow(2).sum((-2, -1)).to(**kw)  # tr(A_0^-1) = |L_0^-1|_F^2
        feats = model.features
        self.freq_t = feats.scaled_frequencies().detach().to(**kw).transpose(-1, -2)  # (G,in,D)
        self.phase = feats.phase.to(**kw).unsqueeze(1)  # (G, 1, D)
        self.amp = (feats.signal_std.detach() * math.sqrt(2.0 / D)).to(**kw)[:, None, None]
        self.x_mean, self.x_std = model.x_mean.to(**kw), model.x_std.to(**kw)
        self.capacity = int(capacity) if self.track else 0
        H, B = self.capacity, self.batch
        # U_t^T, t-major: appending u is a contiguous write (a D-major copy for the first
        # product cost more in its strided writes than it saved, BENCHMARKS.md)
        self.u_hist_t = torch.zeros(G, B, H, D, **kw)
        self.v = self.v0.unsqueeze(1).expand(G, B, D, M).clone()  # whitened means
        self.steps = 0
        # embedding statistics (see BeliefEmbedding), registered before the first update
        self.probes: Tensor | None = None  # (G, D, M * K + K) whitened probe directions
        self.mean_acc: Tensor | None = None  # (G, B, K): probes^T (v_t - v_0)
        self.cov_acc: Tensor | None = None  # (G, B, K): sum_j (r_k^T u_j)^2
        self.embed_dim = 0

    # ------------------------------------------------------------------ per step
    def features(self, x: Tensor) -> Tensor:
        """Whitened features of raw inputs: ``x (B, in_dim) -> psi (G, B, D)``."""
        xn = (x - self.x_mean) / self.x_std
        phi = self.amp * torch.cos(xn @ self.freq_t + self.phase)
        return phi @ self.whiten_t  # psi = L_0^-1 phi

    def predict(self, psi: Tensor) -> Prediction:
        """Predictive at whitened features ``psi (G, B, D)`` under each particle's posterior
        (thesis 3.1: mean ``phi^T w_t``, variance ``noise_var (1 + phi^T A_t^-1 phi)``)."""
        g = psi
        t = self.steps
        if t > 0:
            # c = U^T psi and U c as row-vector x matrix products against the one t-major
            # history: (1 x D)(D x t) through a transposed view, then (1 x t)(t x D)
            hist = self.u_hist_t[..., :t, :]  # (G, B, t, D)
            coef = psi.unsqueeze(-2) @ hist.mT  # (G, B, 1, t)
            g = psi - (coef @ hist).squeeze(-2)  # (I - U U^T) psi
        quad = (g * psi).sum(-1).clamp_min(0.0)
        mean = (psi.unsqueeze(-1) * self.v).sum(-2)  # (G, B, M)
        return Prediction(mean, quad, psi, g)

    def sample(self, pred: Prediction, eps: Tensor) -> Tensor:
        """``y = mean + sqrt(noise_var (1 + quad)) eps``: ``(G, B, M)`` normalised targets."""
        std = torch.sqrt(self.noise_var[:, None] * (1.0 + pred.quad))
        return pred.mean + std.unsqueeze(-1) * eps

    def observe(self, pred: Prediction, y: Tensor) -> None:
        """BayesUpdate (thesis eq. 3.3) of every particle with its observation ``y (G, B, M)``
        at the features of ``pred``: a rank-one update, ``u = (I - U U^T) psi / d``."""
        if not self.track:
            return
        t = self.steps
        if t >= self.capacity:
            raise RuntimeError(f"TrackedPosterior capacity {self.capacity} exceeded")
        d = torch.sqrt(1.0 + pred.quad).unsqueeze(-1)  # (G, B, 1)
        u = pred.coef / d
        beta = (y - pred.mean) / d  # (G, B, M)
        self.u_hist_t[..., t, :] = u
        self.v += u.unsqueeze(-1) * beta.unsqueeze(-2)
        if self.probes is not None:
            pu = u @ self.probes  # (G, B, M * K + K)
            K, M = self.embed_dim, self.num_targets
            mean_pu = pu[..., : M * K].reshape(*pu.shape[:-1], M, K)
            self.mean_acc = self.mean_acc + (beta.unsqueeze(-1) * mean_pu).sum(-2)
            self.cov_acc = self.cov_acc + pu[..., M * K :].pow(2)
        self.steps = t + 1

    # ------------------------------------------------------------------ embedding statistics
    def embedding_statistics(self, mean_proj: Tensor, cov_dirs: Tensor) -> tuple[Tensor, Tensor]:
        """``(P_w^T vec(w_t - w_0) (B, K), c_t (B, G * K))`` for the raw projections
        ``mean_proj (G * D * M, K)`` and directions ``cov_dirs (G, D, K)`` (see
        :class:`BeliefEmbedding`); kept up to date incrementally from the first call on."""
        G, D, M = self.num_groups, self.num_features, self.num_targets
        K = cov_dirs.shape[-1]
        if self.probes is None:
            if self.steps > 0:
                raise RuntimeError("call embedding_statistics once before the first update")
            kw = {"dtype": self.dtype, "device": self.device}
            pw = mean_proj.to(**kw).reshape(G, D, M * K)
            # p^T (w_t - w_0) = (L_0^-1 p)^T (v_t - v_0), and
            # r^T (A_0^-1 - A_t^-1) r = sum_j ((L_0^-1 r)^T u_j)^2
            self.probes = self.whiten @ torch.cat([pw, cov_dirs.to(**kw)], -1)
            self.mean_acc = torch.zeros(G, self.batch, K, **kw)
            self.cov_acc = torch.zeros(G, self.batch, K, **kw)
            self.embed_dim = K
        cov = (self.cov_acc / self.trace0[:, None, None]).permute(1, 0, 2).reshape(self.batch, -1)
        return self.mean_acc.sum(0), cov


class DenseBelief:
    """The belief of a real episode: one posterior per model, full Cholesky factor, updated
    with :func:`blr.update` (thesis 3.3) after every real step; O(D^2) per step."""

    def __init__(self, model: BLRRegressor) -> None:
        self.model = model
        self.post0 = model._require_posterior()
        self.post = self.post0
        self.w0 = blr.posterior_mean(self.post0)  # (G, D, M)
        self.a0_inv = torch.cholesky_inverse(self.post0.chol)
        self.trace0 = self.a0_inv.diagonal(dim1=-2, dim2=-1).sum(-1)
        self.steps = 0
        self.batch = 1

    def observe_raw(self, x: Tensor, t_norm: Tensor) -> None:
        """Update with one real input ``x (in_dim,)`` and normalised target ``t_norm (O,)``."""
        phi = self.model.phi(self.model.normalize_inputs(x))  # (G, D)
        self.post = blr.update(self.post, phi, self.model.grouped(t_norm))
        self.steps += 1
        if self.steps % REFACTORIZE_EVERY == 0:  # repair the round-off of many updates
            self.post = blr.refactorize(self.post)

    def embedding_statistics(self, mean_proj: Tensor, cov_dirs: Tensor) -> tuple[Tensor, Tensor]:
        dw = (blr.posterior_mean(self.post) - self.w0).reshape(1, -1)
        mean = dw @ mean_proj.to(dw.dtype)
        # r^T (A_0^-1 - A_t^-1) r = r^T A_0^-1 r - |L_t^-1 r|^2
        z = torch.linalg.solve_triangular(self.post.chol, cov_dirs.to(dw.dtype), upper=False)
        base = (cov_dirs * (self.a0_inv @ cov_dirs)).sum(-2)  # (G, K)
        red = (base - z.pow(2).sum(-2)) / self.trace0[:, None]
        return mean, red.reshape(1, -1)


class BeliefEmbedding:
    """A fixed random projection of the particles' posterior statistics (thesis 3.3, last
    paragraph): ``e = tanh(P_w vec(w_t - w_0) + P_c c_t)``, ``K`` dims, bounded in (-1, 1).

    ``c_t`` holds ``r_k^T (A_0^-1 - A_t^-1) r_k / tr(A_0^-1)`` for random directions ``r_k``:
    how much the posterior covariance has shrunk. Both statistics are zero for the fitted
    posterior, so the embedding of "nothing new learned" is 0, whichever the epoch. The
    thesis does not say which statistics it projects nor how it squashes; these are bounded,
    cheap to track and change with every observation. Projections are Gaussian, drawn once
    from ``generator``.

    Args:
        models: the regressors whose posteriors are embedded, in order.
        dim: K.
    """

    def __init__(self, models: list[BLRRegressor], dim: int, generator: torch.Generator) -> None:
        if int(dim) < 1:
            raise ValueError(f"belief embedding dim K must be >= 1, received {dim}")
        self.dim = int(dim)
        shapes = [(m.num_groups, m.num_features, m.targets_per_group) for m in models]
        n_stats = sum(G * D * M for G, D, M in shapes)
        n_cov = sum(G for G, _, _ in shapes) * self.dim
        self.mean_proj: list[Tensor] = []  # (G * D * M, K)
        self.cov_dirs: list[Tensor] = []  # (G, D, K)
        self.cov_proj: list[Tensor] = []  # (G * K, K)
        for G, D, M in shapes:
            pw = torch.randn(G * D * M, self.dim, generator=generator, dtype=torch.float64)
            self.mean_proj.append(pw / math.sqrt(n_stats))
            self.cov_dirs.append(
                torch.randn(G, D, self.dim, generator=generator, dtype=torch.float64)
            )
            pc = torch.randn(G * self.dim, self.dim, generator=generator, dtype=torch.float64)
            self.cov_proj.append(pc * math.sqrt(self.dim / n_cov))

    def __call__(self, beliefs: list[TrackedPosterior] | list[DenseBelief]) -> Tensor:
        """``(B, K)`` embeddings of the particles' beliefs (one belief per model)."""
        if len(beliefs) != len(self.mean_proj):
            raise ValueError(
                f"expected {len(self.mean_proj)} beliefs (one per model), received {len(beliefs)}"
            )
        pre = 0.0
        for b, pw, dirs, pc in zip(beliefs, self.mean_proj, self.cov_dirs, self.cov_proj):
            mean, cov = b.embedding_statistics(pw, dirs)
            pre = pre + mean + cov @ pc.to(cov.dtype)
        return torch.tanh(pre)
