"""Held-out variance recalibration of a fitted regressor (not in the thesis).

With a few hundred points and D = 50 random features, the BLR posterior pins every feature
direction, and its predictive variance stays small far from the data, where the exact GP's
would return to the prior (random features' "variance starvation"). After two Pendulum
episodes one-step errors reach 13-24 predictive sds along a policy's path
(docs/findings.md), and the policy search exploits those confident errors.

The remedy here is one scale per output group, chosen on data the fit has not seen: the
newest real episode, predicted by the models fitted before it. With ``q = phi^T A^-1 phi`` and
the noise variance ``s2`` of each group, the scale ``k`` minimises the mean negative log
predictive density of the episode's normalised targets under ``N(mean, s2 (1 + k^2 q))``, over
a grid ``1 <= k <= max_scale``: only the epistemic part is scaled, never below the fit's own.
The next fit's posterior is then tempered by ``k^2`` (:func:`blr.temper`: covariance times
``k^2``, mean kept), so the rollouts and the belief updates see the wider posterior.
"""

from __future__ import annotations

import torch
from torch import Tensor

from bayes_policy_search.models.regressor import BLRRegressor

GRID_POINTS = 61
"""Scales tried, log-spaced from 1 to ``max_scale``."""


def heldout_nll(r2: Tensor, q: Tensor, noise_var: Tensor, scale: Tensor) -> Tensor:
    """Mean negative log predictive density (without the ``log 2 pi`` constant) of squared
    residuals ``r2 (G, N, M)`` with fitted quadratic forms ``q (G, N, M)`` and noise
    ``noise_var (G,)``, at every scale of ``scale (K,)``: ``(G, K)``."""
    v = noise_var[:, None, None, None] * (1.0 + scale.pow(2)[None, :, None, None] * q[:, None])
    return 0.5 * (v.log() + r2[:, None] / v).mean((-2, -1))


@torch.no_grad()
def heldout_scale(
    model: BLRRegressor, x: Tensor, y: Tensor, *, current: Tensor, max_scale: float
) -> Tensor:
    """The recalibration scale ``(G,)`` of ``model`` on held-out raw ``x (N, in)``, ``y (N, O)``.

    ``current (G,)`` is the scale the model's posterior is tempered with now (its ``q`` is
    divided by ``current^2`` first), so the result is relative to the untempered fit.
    """
    x, y = x.to(torch.float64), y.to(torch.float64)
    xn = model.normalize_inputs(x)
    post = model._require_posterior()
    mean, var = model.predict_normalized(xn)
    t = model.targets(x, y)
    noise = post.noise_var  # (G,)
    r2 = model.grouped((t - mean).pow(2))  # (G, N, M)
    q = (model.grouped(var) / noise[:, None, None] - 1.0).clamp_min(0.0)
    q = q / current.to(q.dtype).pow(2)[:, None, None]
    grid = torch.logspace(0.0, torch.log10(torch.tensor(float(max_scale))), GRID_POINTS)
    nll = heldout_nll(r2, q, noise, grid.to(torch.float64))  # (G, K)
    return grid.to(torch.float64)[nll.argmin(-1)]  # the first (smallest) minimiser on ties
