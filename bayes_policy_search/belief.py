"""Per-particle posteriors for imagined rollouts and real episodes (thesis section 3.3); their
embedding is :mod:`bayes_policy_search.belief_embedding`.

Every Monte Carlo particle of a rollout carries its own posterior over the weights of each
regressor (its "information state" ``x`` in thesis eq. 3.3) and updates it with the transition
it has just imagined (``BayesUpdate``). All particles start from the fitted posterior, with
precision ``A_0 = L_0 L_0^T``.

**Rollouts** (:class:`TrackedPosterior`) work in whitened coordinates ``psi = L_0^-1 phi``, in
which the fitted precision is the identity and ``phi^T A_0^-1 phi = |psi|^2``. After ``t``
updates with ``psi_1 .. psi_t`` the inverse of the whitened precision is, by repeated rank-one
(Sherman-Morrison) updates,

    (I + sum_j psi_j psi_j^T)^-1 = I - U_t^T U_t,   u_j = g_j / d_j,  d_j = sqrt(1 + psi_j^T g_j),
    g_j = (I - U_{j-1}^T U_{j-1}) psi_j,

(rows ``u_j`` of ``U_t``), so for a new ``psi``, with ``c = U_t psi``:

    phi^T A_t^-1 phi = |psi|^2 - |c|^2,   phi^T w_t = phi^T w_0 + c^T z_t,
    z_j = (y_j - mean_j) / d_j,

and the update appends ``u = (psi - U_t^T c) / d`` to ``U`` and ``z`` to ``z_t``: the rank-one
update of thesis eq. 3.3, one observation at a time. Per particle and step that is one GEMM row
against the shared ``L_0^-1`` plus the products with the ``t x D`` history, and no D x D matrix
per particle (memory O(H D) per particle). The history products are the costly part of a
rollout: on the CPU they run in the fused kernel of :mod:`bayes_policy_search.kernels` (one
pass over the rows, one call per model and step), elsewhere as two batched torch products
(``kernel="torch"``, also the reference the tests hold the kernel to). A dual form in torch
ops (store ``psi_j`` and ``R_t = chol(I + Psi_t Psi_t^T)^-1``: one pass over the features plus
O(t^2)) moved fewer bytes but needed five batched products of tiny matrices per step instead of
two, and was slower (346 vs 320 ms per Pendulum generation, before the fused kernel existed).

Precision: only the history (the rows ``g_j = d_j u_j``, the memory-bound part) and its two
products run in ``dtype``. The whitened features ``psi``, ``|psi|^2``, the means (``phi^T w_0``
from the raw features, plus ``c^T z``) and the states are always float64. On an ill-conditioned
fit the whitening itself needs float64: ``L_0^-1`` has entries up to ``1 / sqrt(ridge)``, and a
float32 ``psi`` there moved the fitness by 20 % (measured while writing this). With float32 only
in the history, the fitness on a well-conditioned fit stays within 1e-7 of its own Monte Carlo
standard error (tests/test_rollout.py allows 1e-2); on that ill-conditioned fit it stayed
within 1e-3 before the fallback below existed (one measurement), and now falls back. Whitening
bounds the normalised rows, ``|u_j| <= 1`` (``I - U^T U`` is a covariance between 0 and I), but
the products still lose orthogonality where ``|psi|^2`` is large, far from the data: above
:data:`FLOAT32_MAX_PRIOR_QUAD` a float32 history is not trusted and the rollout engine
recomputes in float64. The same recursion run on ``A_0^-1`` itself (entries up to
``1 / ridge``) lost positive definiteness within 20 steps in float32.

**Real episodes** (:class:`DenseBelief`, one particle) keep the full Cholesky factor and use
:func:`bayes_policy_search.models.blr.update` (thesis 3.3), O(D^2) per step whatever the episode
length. Tests check both against a refit.

Both are rollout-local state built from a fitted regressor and mutated step by step; the
regressor itself is never touched.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor

from bayes_policy_search import kernels
from bayes_policy_search.models import blr
from bayes_policy_search.models.regressor import BLRRegressor

REFACTORIZE_EVERY = 1000
"""A real-episode belief recomputes its Cholesky factor from its statistics this often."""

FLOAT32_MAX_PRIOR_QUAD = 1e4
"""Largest ``|psi|^2 = phi^T A_0^-1 phi`` (fitted predictive variance over noise variance) a
float32 history is trusted with. Its products carry absolute errors of about
``eps_32 |psi|^2 sqrt(t)`` in ``quad``, so at 1e4 the predictive variance ``noise_var (1 +
quad)`` is off by well under 1 %. Far outside the data (``|psi|^2`` of 1e6 and more, seen on
MountainCar, seed 4, epoch 6) the Sherman-Morrison recursion loses orthogonality in float32
and diverges to inf; :attr:`TrackedPosterior.float32_trusted` turns False and the rollout
engine reruns that generation in float64."""


class Features(NamedTuple):
    """What :meth:`TrackedPosterior.features` computed, for :meth:`TrackedPosterior.predict`."""

    psi: Tensor  # (G, B, D) whitened features L_0^-1 phi (float64)
    mean0: Tensor  # (G, B, M) phi^T w_0, the mean under the fitted posterior (float64)


class Prediction(NamedTuple):
    """What :meth:`TrackedPosterior.predict` computed, for :meth:`TrackedPosterior.observe`."""

    mean: Tensor  # (G, B, M) predictive mean of the normalised targets (float64)
    quad: Tensor  # (G, B) phi^T A_t^-1 phi; predictive variance is noise_var (1 + quad)
    g: Tensor  # (G, B, D) (I - U_t^T U_t) psi, the next history row once observed
    pg: Tensor | None = None  # (G, B, M K + K) probes^T g, if the fused kernel computed it


class TrackedPosterior:
    """Posteriors of one regressor for ``B`` particles, tracked through a rollout.

    Shapes: ``G`` groups, ``D`` features, ``M`` targets per group (see
    :class:`~bayes_policy_search.models.regressor.BLRRegressor`).

    The history keeps ``g_j = d_j u_j`` (unnormalised rows) with ``1 / d_j^2`` beside them, so
    that a step is ``k = G_t psi``, ``c_j = k_j / d_j`` and ``g = psi - G_t^T (k / d^2)`` (one
    fused ``baddbmm``); nothing D-dimensional is rescaled per step.

    Args:
        model: a fitted regressor; its posterior is the common starting point.
        batch: B, the number of particles (e.g. ``C * P``).
        capacity: the most updates this state will take (the horizon H).
        track: if False, :meth:`observe` is a no-op (the thesis's "sans hyperstate" ablation).
        dtype: of the history (float32 halves the memory traffic that dominates a rollout);
            features, means and variances are float64 whatever this is.
        kernel: how :meth:`predict` runs the history products: ``"fused"``, the numba kernel of
            :mod:`bayes_policy_search.kernels` (CPU only, one pass over the history); ``"torch"``,
            batched torch ops (any device; the reference); ``"auto"``, fused on the CPU when torch
            uses one thread (see :func:`resolve_kernel`).
        workspace: a dict this posterior may keep its history buffers in, for the next
            posterior of the same shapes to reuse (its contents are overwritten). One dict per
            posterior alive at a time: two live posteriors must not share one.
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
        kernel: str = "auto",
        workspace: dict | None = None,
    ) -> None:
        post = model._require_posterior()
        self.batch, self.track = int(batch), bool(track)
        self.dtype, self.device = dtype, torch.device(device)
        self.fused = resolve_kernel(kernel, self.device) == "fused"
        kw64 = {"dtype": torch.float64, "device": self.device}
        # D: the posterior's weights per group, the random features and any linear ones
        G, D, M = model.num_groups, model.feature_dim, model.targets_per_group
        self.num_groups, self.num_features, self.num_targets = G, D, M
        chol = post.chol.detach()
        eye = torch.eye(D, dtype=chol.dtype, device=chol.device).expand(G, D, D)
        whiten = torch.linalg.solve_triangular(chol, eye, upper=False)  # L_0^-1, in float64
        self.whiten = whiten  # (G, D, D) float64, for the embedding probes
        feats = model.features
        R = model.num_features  # random features; rows R: of the weights are linear ones
        amp = feats.signal_std.detach().to(torch.float64) * math.sqrt(2.0 / R)  # (G,)
        # phi = amp cos(((x - x_mean) / x_std) Omega^T + b): fold the input normalisation into
        # the frequencies and phases, and amp into the matrices that multiply cos(.)
        freq_t = feats.scaled_frequencies().detach().to(torch.float64).transpose(-1, -2)
        x_mean, x_std = model.x_mean.to(torch.float64), model.x_std.to(torch.float64)
        self.freq_t = (freq_t / x_std[:, None]).to(**kw64)  # (G, in, R)
        shift = ((x_mean / x_std) @ freq_t).unsqueeze(1)  # (G, 1, R)
        self.phase = (feats.phase.to(torch.float64).unsqueeze(1) - shift).to(**kw64)
        whiten_t = whiten.transpose(-1, -2)  # (G, D, D): phi @ whiten_t is psi
        self.whiten_t = (amp[:, None, None] * whiten_t[:, :R]).contiguous().to(**kw64)
        w0 = blr.posterior_mean(post).detach()  # (G, D, M)
        self.w0_amp = (amp[:, None, None] * w0[:, :R]).to(**kw64)
        # linear features c ((x - x_mean) / x_std): x @ (c W / x_std) - (c x_mean / x_std) @ W
        # for each matrix W that multiplies them (the whitening's and the mean's rows R:)
        self.linear: tuple[Tensor, Tensor, Tensor, Tensor] | None = None
        if model.linear:
            c = model.linear_scale.detach().to(torch.float64)[:, None, None] / x_std[:, None]
            lin_w, lin_m = c * whiten_t[:, R:], c * w0[:, R:]  # (G, in, D), (G, in, M)
            self.linear = tuple(
                t.contiguous().to(**kw64)
                for t in (
                    lin_w,
                    -(x_mean @ lin_w).unsqueeze(1),
                    lin_m,
                    -(x_mean @ lin_m).unsqueeze(1),
                )
            )  # type: ignore[assignment]
        self.noise_var = post.noise_var.detach().to(**kw64)  # (G,)
        self.trace0 = whiten.pow(2).sum((-2, -1)).to(**kw64)  # tr(A_0^-1) = |L_0^-1|_F^2
        self.capacity = int(capacity) if self.track else 0
        H, B = self.capacity, self.batch

        def buffer(name: str, shape: tuple[int, ...], dt: torch.dtype) -> Tensor:
            # never read beyond ``steps``, so uninitialised, and reused from ``workspace``: no
            # zero-fill and no fresh pages every generation (results/oneoff/profile_generation.py)
            buf = None if workspace is None else workspace.get(name)
            if buf is None or buf.shape != shape or buf.dtype != dt or buf.device != self.device:
                buf = torch.empty(shape, dtype=dt, device=self.device)
                if workspace is not None:  # one buffer per name: memory as without reuse
                    workspace[name] = buf
            return buf

        self.g_hist = buffer("g", (G, B, H, D), dtype)  # rows g_j, t-major
        self.dinv2_hist = buffer("dinv2", (G, B, H), dtype)  # 1 / d_j^2
        self.zeta_hist = buffer("zeta", (G, B, H, M), torch.float64)  # (y_j - mean_j) / d_j^2
        self.steps = 0
        self._slot_pending: Tensor | None = None  # history row t, if the kernel filled it
        self.max_prior_quad = torch.zeros((), **kw64)  # max |psi|^2 seen, for float32_trusted
        # embedding statistics (see BeliefEmbedding), registered before the first update
        self.probes: Tensor | None = None  # (G, D, M * K + K) whitened probe directions
        self.mean_acc: Tensor | None = None  # (G, B, K): probes^T (v_t - v_0)
        self.cov_acc: Tensor | None = None  # (G, B, K): sum_j (r_k^T u_j)^2
        self.embed_dim = 0

    # ------------------------------------------------------------------ per step
    def features(self, x: Tensor) -> Features:
        """Whitened features and fitted-posterior mean at raw inputs ``x (B, in_dim)``."""
        x = x.to(torch.float64)
        if self.num_groups == 1 and self.linear is None:
            # one group (the reward, a shared-covariance model): 2-D GEMMs, the same products
            # as the batched ones below at about 2/3 of a batch-of-one bmm's time with MKL
            cos = torch.addmm(self.phase[0], x, self.freq_t[0]).cos_()
            psi, mean = cos @ self.whiten_t[0], cos @ self.w0_amp[0]
            return Features(psi.unsqueeze(0), mean.unsqueeze(0))
        x = x.expand(self.num_groups, *x.shape)
        cos = torch.baddbmm(self.phase, x, self.freq_t).cos_()
        if self.linear is None:
            return Features(cos @ self.whiten_t, cos @ self.w0_amp)
        lin_w, shift_w, lin_m, shift_m = self.linear
        psi = torch.baddbmm(shift_w, x, lin_w).baddbmm_(cos, self.whiten_t)
        mean = torch.baddbmm(shift_m, x, lin_m).baddbmm_(cos, self.w0_amp)
        return Features(psi, mean)

    def predict(self, feats: Features, active: Tensor | None = None) -> Prediction:
        """Predictive at ``feats`` under each particle's posterior (thesis 3.1: mean
        ``phi^T w_t``, variance ``noise_var (1 + phi^T A_t^-1 phi)``).

        ``active (B,)`` bool, or None for all: the particles whose prediction will be read.
        The others (imagined episodes that have ended) get some finite prediction: the fused
        kernel skips their history, the torch ops compute it anyway, and neither lets them
        decide :attr:`float32_trusted`."""
        psi, mean = feats
        if active is not None and (active.shape != (self.batch,) or active.dtype != torch.bool):
            raise ValueError(
                f"active must be a ({self.batch},) bool tensor, received {tuple(active.shape)} "
                f"{active.dtype}"
            )
        if self.fused and self.track and not psi.requires_grad:  # numba sees no autograd
            return self._predict_fused(psi, mean, active)
        t = self.steps
        quad = torch.linalg.vector_norm(psi, dim=-1, dtype=torch.float64).square()
        if self.track and self.dtype != torch.float64:
            seen = quad if active is None else quad[:, active]
            if seen.numel():
                self.max_prior_quad = torch.maximum(self.max_prior_quad, seen.max())
        if t == 0:  # also tracking off: the fitted posterior for every particle
            return Prediction(mean, quad, psi.to(self.dtype))
        G, B, D = self.num_groups, self.batch, self.num_features
        hist = self.g_hist[:, :, :t].reshape(G * B, t, D)  # a view: (G, B) rows merge
        psi = psi.to(self.dtype).view(G * B, 1, D)
        # k = G_t psi as (1 x D)(D x t) per particle, through a transposed view
        k = torch.bmm(psi, hist.mT)  # (G B, 1, t)
        a = k * self.dinv2_hist[..., :t].reshape(G * B, 1, t)  # c_j^2 = k_j a_j, c_j = k_j / d_j
        quad = (quad - (k * a).sum((-2, -1), dtype=torch.float64).view(G, B)).clamp_min_(0.0)
        zeta = self.zeta_hist[..., :t, :].reshape(G * B, t, -1)
        if self.num_targets == 1:  # a (B, t) dot product, not a batch of 1 x 1 products
            mean = mean + (k.mT * zeta).sum(-2).view(G, B, 1)
        else:
            mean = mean + torch.bmm(k.to(torch.float64), zeta).view(G, B, -1)
        # g = psi - sum_j c_j u_j = psi - G_t^T a: one (1 x t)(t x D) product per particle
        g = torch.baddbmm(psi, a, hist, alpha=-1.0)
        return Prediction(mean, quad, g.view(G, B, D))

    def _predict_fused(self, psi: Tensor, mean: Tensor, active: Tensor | None) -> Prediction:
        """:meth:`predict` (tracking on) by :func:`kernels.history_step`: the same math, one
        pass over the history, the embedding's probe projections of ``g`` included."""
        G, B, D, M = self.num_groups, self.batch, self.num_features, self.num_targets
        N, H = G * B, self.capacity
        kw64 = {"dtype": torch.float64, "device": self.device}
        # the kernel trusts its shapes (no bounds checks): say what is wrong here instead
        if psi.shape != (G, B, D) or mean.shape != (G, B, M):
            raise ValueError(
                f"features must be psi ({G}, {B}, {D}) and mean ({G}, {B}, {M}) (G, B, D / M), "
                f"received {tuple(psi.shape)} and {tuple(mean.shape)}: use features(x)"
            )
        psi = psi.contiguous()
        mean = mean.clone(memory_format=torch.contiguous_format)
        quad = torch.empty(G, B, **kw64)
        t = self.steps
        if t < H and self._slot_pending is None:
            # the kernel writes g straight into history row t, where observe would copy it (a
            # strided copy of 11 ms a Pendulum generation); observe checks it is this one
            g = self.g_hist[:, :, t]
            self._slot_pending = g
        else:  # a second prediction before observe, or no row left: a row of its own
            g = torch.empty(G, B, D, dtype=self.dtype, device=self.device)
        probes = self._probes64_t if self.probes is not None else torch.empty(G, 0, D, **kw64)
        pg = torch.empty(G, B, probes.shape[1], **kw64)
        live = np.zeros(0, np.bool_)  # empty: every particle
        if active is not None:
            live = active.to(torch.bool).contiguous().numpy()
        max_quad0 = kernels.history_step(
            self.g_hist.view(N, H, D).numpy(), self.dinv2_hist.view(N, H).numpy(),
            self.zeta_hist.view(N, H, M).numpy(), t, psi.view(N, D).numpy(),
            mean.view(N, M).numpy(), quad.view(N).numpy(), g.view(N, D).numpy(),
            probes.numpy(), pg.view(N, -1).numpy(), B, live,
        )  # fmt: skip
        if self.dtype != torch.float64:
            self.max_prior_quad = self.max_prior_quad.clamp_min(max_quad0)
        return Prediction(mean, quad, g, pg if self.probes is not None else None)

    def sample(self, pred: Prediction, eps: Tensor, aleatoric: bool = True) -> Tensor:
        """``y = mean + sqrt(noise_var (1 + quad)) eps``: ``(G, B, M)`` normalised targets.
        ``aleatoric=False``: ``sqrt(noise_var quad)``, the epistemic part only
        (``BPSConfig.imagined_noise = "epistemic"``)."""
        std = torch.sqrt(self.noise_var[:, None] * (float(aleatoric) + pred.quad))
        return pred.mean + std.unsqueeze(-1) * eps

    def observe(self, pred: Prediction, y: Tensor) -> None:
        """BayesUpdate (thesis eq. 3.3) of every particle with its observation ``y (G, B, M)``
        at the features of ``pred``: a rank-one update, the new row ``g = (I - U^T U) psi``."""
        if not self.track:
            return
        t = self.steps
        if t >= self.capacity:
            raise RuntimeError(f"TrackedPosterior capacity {self.capacity} exceeded")
        in_place = pred.g is self._slot_pending  # the fused kernel wrote row t already
        self._slot_pending = None
        if in_place and (self.probes is None or pred.pg is not None):
            self._observe_fused(pred, y)
            return
        if not in_place:
            self.g_hist[:, :, t] = pred.g
        dinv2 = 1.0 / (1.0 + pred.quad)  # 1 / d^2, (G, B)
        resid = y - pred.mean  # (G, B, M)
        self.dinv2_hist[..., t] = dinv2
        zeta = resid * dinv2.unsqueeze(-1)
        self.zeta_hist[..., t, :] = zeta
        if self.probes is not None:
            pg = pred.pg
            if pg is None:
                pg = (pred.g @ self.probes).to(torch.float64)  # probes^T g = d probes^T u
            K, M = self.embed_dim, self.num_targets
            mean_pg = pg[..., : M * K].reshape(*pg.shape[:-1], M, K)
            # beta probes^T u = (resid / d)(probes^T g / d) = zeta probes^T g
            self.mean_acc += (zeta.unsqueeze(-1) * mean_pg).sum(-2)
            self.cov_acc += pg[..., M * K :].square() * dinv2.unsqueeze(-1)
        self.steps = t + 1

    def _observe_fused(self, pred: Prediction, y: Tensor) -> None:
        """The rest of :meth:`observe` (row t is in place) by :func:`kernels.observe_step`."""
        G, B, M, H, t = self.num_groups, self.batch, self.num_targets, self.capacity, self.steps
        N = G * B
        kw64 = {"dtype": torch.float64, "device": self.device}
        if y.shape != (G, B, M):
            raise ValueError(f"y must be ({G}, {B}, {M}) (G, B, M), received {tuple(y.shape)}")
        if self.probes is None:
            pg = mean_acc = cov_acc = torch.empty(N, 0, **kw64)
        else:
            pg, mean_acc, cov_acc = pred.pg, self.mean_acc, self.cov_acc
        kernels.observe_step(
            self.dinv2_hist.view(N, H).numpy(), self.zeta_hist.view(N, H, M).numpy(), t,
            pred.quad.reshape(N).numpy(), pred.mean.reshape(N, M).numpy(),
            y.to(torch.float64).contiguous().view(N, M).numpy(), pg.reshape(N, -1).numpy(),
            mean_acc.view(N, -1).numpy(), cov_acc.view(N, -1).numpy(),
        )  # fmt: skip
        self.steps = t + 1

    @property
    def float32_trusted(self) -> bool:
        """False if a reduced-precision history met a ``|psi|^2`` above
        :data:`FLOAT32_MAX_PRIOR_QUAD` (always True in float64 or with tracking off)."""
        return bool(self.max_prior_quad <= FLOAT32_MAX_PRIOR_QUAD)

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
            kw64 = {"dtype": torch.float64, "device": self.device}
            pw = mean_proj.to(**kw64).reshape(G, D, M * K)
            # p^T (w_t - w_0) = (L_0^-1 p)^T (v_t - v_0), and
            # r^T (A_0^-1 - A_t^-1) r = sum_j ((L_0^-1 r)^T u_j)^2
            probes = self.whiten.to(**kw64) @ torch.cat([pw, cov_dirs.to(**kw64)], -1)
            self.probes = probes.to(self.dtype)
            self._probes64_t = probes.mT.contiguous()  # (G, E, D) for the fused kernel
            self.mean_acc = torch.zeros(G, self.batch, K, **kw64)
            self.cov_acc = torch.zeros(G, self.batch, K, **kw64)
            self.embed_dim = K
        cov = (self.cov_acc / self.trace0[:, None, None]).permute(1, 0, 2).reshape(self.batch, -1)
        return self.mean_acc.sum(0), cov


def resolve_kernel(kernel: str, device: torch.device | str) -> str:
    """``"fused"`` or ``"torch"`` for a requested history kernel (``"auto"``, ``"fused"`` or
    ``"torch"``) on ``device``; a clear error where ``"fused"`` cannot run. ``"auto"`` is fused
    on the CPU when torch runs on one thread (the default of scripts/train.py)."""
    if kernel not in ("auto", "fused", "torch"):
        raise ValueError(f"kernel must be 'auto', 'fused' or 'torch', received {kernel!r}")
    cpu = torch.device(device).type == "cpu"
    if kernel == "fused" and not (cpu and kernels.AVAILABLE):
        why = "numba is not installed" if cpu else f"it runs on the CPU only, not {device}"
        raise ValueError(f"kernel='fused' cannot run: {why}; use kernel='torch' or 'auto'")
    if kernel == "auto":
        # the kernel runs on one thread; with more, torch's threaded products were faster
        # (Pendulum, 2 threads, quiet machine: 162 ms against 186 ms a generation; BENCHMARKS.md)
        one_thread = torch.get_num_threads() == 1
        return "fused" if cpu and kernels.AVAILABLE and one_thread else "torch"
    return kernel


class DenseBelief:
    """The belief of a real episode: one posterior per model, full Cholesky factor, updated
    with :func:`blr.update` (thesis 3.3) after every real step; O(D^2) per step.

    Args:
        model: a fitted regressor (its posterior is where the belief starts).
        batch: None for one episode; ``B`` for ``B`` episodes run in lockstep (evaluation), the
            posterior then carries a batch dim after the group dim, ``(G, B, ...)``, and
            :meth:`observe_raw` takes ``(B, ...)`` inputs.
    """

    def __init__(self, model: BLRRegressor, batch: int | None = None) -> None:
        self.model = model
        post0 = model._require_posterior()
        self.batched = batch is not None
        self.batch = 1 if batch is None else int(batch)
        if self.batched:  # (G, ...) -> (G, 1, ...): broadcasts against (G, B, ...) updates
            fields = dataclasses.fields(post0)
            post0 = dataclasses.replace(
                post0, **{f.name: getattr(post0, f.name).unsqueeze(1) for f in fields}
            )
        self.post0 = post0
        self.post = post0
        self.w0 = blr.posterior_mean(post0)  # (G, [1,] D, M)
        self.a0_inv = torch.cholesky_inverse(post0.chol)
        self.trace0 = self.a0_inv.diagonal(dim1=-2, dim2=-1).sum(-1)
        self.steps = 0

    def observe_raw(self, x: Tensor, t_norm: Tensor) -> None:
        """Update with a real input ``x (in_dim,)`` and normalised target ``t_norm (O,)``, or
        ``(B, in_dim)`` and ``(B, O)`` when batched."""
        phi = self.model.phi(self.model.normalize_inputs(x))  # (G, [B,] D)
        self.post = blr.update(self.post, phi, self.model.grouped(t_norm))
        self.steps += 1
        if self.steps % REFACTORIZE_EVERY == 0:  # repair the round-off of many updates
            self.post = blr.refactorize(self.post)

    def observe_input(self, x: Tensor) -> None:
        """Update at input ``x`` with the target the belief itself predicts there: the
        covariance shrinks exactly as for any observation, the mean stays (a Sherman-Morrison
        step with zero residual). For a model whose targets a caller cannot see."""
        phi = self.model.phi(self.model.normalize_inputs(x))  # (G, [B,] D)
        w = blr.posterior_mean(self.post)  # (G, [B or 1,] D, M)
        y = (phi.unsqueeze(-1) * w).sum(-2)  # (G, [B,] M)
        self.post = blr.update(self.post, phi, y)
        self.steps += 1
        if self.steps % REFACTORIZE_EVERY == 0:
            self.post = blr.refactorize(self.post)

    def reset_rows(self, rows: Tensor) -> None:
        """Back to the fitted posterior for the lockstep episodes where ``rows (B,)`` is True."""
        if not self.batched:
            if bool(rows.reshape(-1)[0]):
                self.post, self.steps = self.post0, 0
            return
        fields = dataclasses.fields(self.post)
        B = self.batch
        new = {}
        for f in fields:
            cur, init = getattr(self.post, f.name), getattr(self.post0, f.name)
            shape = (cur.shape[0], B, *init.shape[2:])
            cur, init = cur.expand(shape), init.expand(shape)
            mask = rows.reshape(1, B, *([1] * (len(shape) - 2)))
            new[f.name] = torch.where(mask, init, cur)
        self.post = dataclasses.replace(self.post, **new)

    def embedding_statistics(self, mean_proj: Tensor, cov_dirs: Tensor) -> tuple[Tensor, Tensor]:
        dw = blr.posterior_mean(self.post) - self.w0  # (G, [B,] D, M)
        dirs = cov_dirs.to(dw.dtype)
        if self.batched:
            dirs = dirs.unsqueeze(1)  # (G, 1, D, K)
        # r^T (A_0^-1 - A_t^-1) r = r^T A_0^-1 r - |L_t^-1 r|^2
        z = torch.linalg.solve_triangular(self.post.chol, dirs, upper=False)
        base = (dirs * (self.a0_inv @ dirs)).sum(-2)  # (G, [1,] K)
        red = (base - z.pow(2).sum(-2)) / self.trace0[..., None]  # (G, [B,] K)
        if not self.batched:
            return dw.reshape(1, -1) @ mean_proj.to(dw.dtype), red.reshape(1, -1)
        B = self.batch
        dw = dw.expand(-1, B, -1, -1).movedim(1, 0).reshape(B, -1)  # rows as unbatched
        red = red.expand(-1, B, -1).movedim(1, 0).reshape(B, -1)
        return dw @ mean_proj.to(dw.dtype), red
