"""The policy's view of a belief: a fixed random projection of the posterior statistics that
:class:`~bayes_policy_search.belief.TrackedPosterior` (rollouts) and
:class:`~bayes_policy_search.belief.DenseBelief` (real episodes) track (thesis 3.3)."""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from bayes_policy_search.belief import DenseBelief, TrackedPosterior
from bayes_policy_search.models.regressor import BLRRegressor


class BeliefEmbedding(nn.Module):
    """A fixed random projection of the particles' posterior statistics (thesis 3.3, last
    paragraph): ``e = tanh(sum_m [P_w^m vec(w_t - w_0)] + P_c c_t)``, ``K`` dims, in (-1, 1).

    ``c_t`` holds ``r_k^T (A_0^-1 - A_t^-1) r_k / tr(A_0^-1)`` for random directions ``r_k``:
    how much each model's posterior covariance has shrunk. Both statistics are zero for the
    fitted posterior, so the embedding of "nothing new learned" is 0, whichever the epoch. The
    thesis does not say which statistics it projects nor how it squashes; these are bounded,
    cheap to track and change with every observation.

    The mean shift enters only for the models in ``include_mean`` (the agent: the dynamics,
    not the reward). A real episode's belief must follow from what the policy sees,
    ``(s, a, s')``, as SB3's ``predict`` carries it (``agents.bps``); the covariance shrinkage
    of the reward model is such a statistic (it does not depend on the observed reward), its
    mean shift is not. Projections are Gaussian, drawn once from ``generator`` and kept as
    buffers, so a checkpoint restores them as they were.

    Args:
        models: the regressors whose posteriors are embedded, in order.
        dim: K.
        generator: source of the projections.
        include_mean: per model, whether its mean shift enters (default: all).
    """

    def __init__(
        self,
        models: list[BLRRegressor],
        dim: int,
        generator: torch.Generator,
        include_mean: list[bool] | None = None,
    ) -> None:
        super().__init__()
        if int(dim) < 1:
            raise ValueError(f"belief embedding dim K must be >= 1, received {dim}")
        self.dim = int(dim)
        self.include_mean = list(include_mean or [True] * len(models))
        if len(self.include_mean) != len(models):
            raise ValueError("include_mean needs one flag per model")
        shapes = [(m.num_groups, m.feature_dim, m.targets_per_group) for m in models]
        n_stats = sum(G * D * M for (G, D, M), inc in zip(shapes, self.include_mean) if inc)
        n_cov = sum(G for G, _, _ in shapes) * self.dim
        self.num_models = len(models)
        for i, (G, D, M) in enumerate(shapes):
            pw = torch.randn(G * D * M, self.dim, generator=generator, dtype=torch.float64)
            self.register_buffer(f"mean_proj{i}", pw / math.sqrt(max(n_stats, 1)))  # (G D M, K)
            dirs = torch.randn(G, D, self.dim, generator=generator, dtype=torch.float64)
            self.register_buffer(f"cov_dirs{i}", dirs)  # (G, D, K)
            pc = torch.randn(G * self.dim, self.dim, generator=generator, dtype=torch.float64)
            self.register_buffer(f"cov_proj{i}", pc * math.sqrt(self.dim / n_cov))  # (G K, K)

    def _get(self, kind: str) -> list[Tensor]:
        return [getattr(self, f"{kind}{i}") for i in range(self.num_models)]

    @property
    def mean_proj(self) -> list[Tensor]:
        return self._get("mean_proj")

    @property
    def cov_dirs(self) -> list[Tensor]:
        return self._get("cov_dirs")

    @property
    def cov_proj(self) -> list[Tensor]:
        return self._get("cov_proj")

    def forward(self, beliefs: list[TrackedPosterior] | list[DenseBelief]) -> Tensor:
        """``(B, K)`` embeddings of the particles' beliefs (one belief per model)."""
        if len(beliefs) != self.num_models:
            raise ValueError(
                f"expected {self.num_models} beliefs (one per model), received {len(beliefs)}"
            )
        pre = 0.0
        parts = zip(beliefs, self.mean_proj, self.cov_dirs, self.cov_proj, self.include_mean)
        for b, pw, dirs, pc, inc in parts:
            mean, cov = b.embedding_statistics(pw, dirs)
            pre = pre + cov @ pc.to(cov.dtype)
            if inc:
                pre = pre + mean
        return torch.tanh(pre)
