"""The user-facing regressor: RFF Bayesian linear regression with normalisation and fitting.

Thesis 3.1: one BLR model per output dimension (``shared_covariance=False``, the default), each
with its own hyperparameters and posterior, or one multi-output model whose outputs share the
features, hyperparameters and covariance (``shared_covariance=True``, used for the pybullet
tasks). Internally both are ``G`` groups of ``M`` target columns: ``G = O, M = 1`` or
``G = 1, M = O``, so rollouts treat them alike.

Inputs are standardised with the data's statistics, targets are ``y`` or ``y - x[..., :O]``
(``delta=True``: the next-state change, when the first O inputs are the state) standardised per
output (``center_targets=False``: scaled by their root mean square, not centred, so that the
model's prior mean is zero in raw units, the thesis's zero-mean weight prior on the targets as
given, and off the data it returns to zero rather than to the data's mean). Hyperparameters
(length-scales, signal amplitude, noise) maximise the log marginal likelihood by L-BFGS in
float64, the noise kept above a floor so that it cannot collapse on deterministic data.

``linear=True`` (not in the thesis) appends the ``in_dim`` standardised inputs, scaled by a
fitted ``sl / sqrt(in_dim)``, to the random features: the kernel is SE + linear,
``k(x, y) = k_SE(x, y) + sl^2 x.y / in_dim`` (a GP with a Bayesian linear mean). Off the
data an SE model returns to the prior mean; the linear part carries the trend of the data
on instead (Pendulum's velocity change is linear in sin(theta) and the torque).
"""

from __future__ import annotations

import math
from copy import deepcopy
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from bayes_policy_search.models import blr
from bayes_policy_search.models.features import RandomFourierFeatures


@dataclass(frozen=True)
class FitResult:
    """Outcome of :meth:`BLRRegressor.fit`."""

    nll_per_point: float  # negative log marginal likelihood / (N * O), normalised units
    iterations: int


class BLRRegressor(nn.Module):
    """RFF-BLR regression of ``O`` outputs on ``in_dim`` inputs.

    Args:
        in_dim: input dimension (``S + A`` for dynamics).
        out_dim: O, the number of outputs.
        num_features: D per group.
        shared_covariance: one multi-output model instead of O independent ones.
        delta: targets are ``y - x[..., :O]`` (requires ``O <= in_dim``).
        kernel: ``"se"`` or a Matern variant, see :class:`RandomFourierFeatures`.
        feature_sampling: ``"iid"`` or ``"qmc"``, see :class:`RandomFourierFeatures`.
        lengthscale, signal_std, noise_std: initial (or, with ``fit(fit_hyperparameters=False)``,
            fixed) hyperparameters in normalised units.
        prior_std: ``tau``, the prior std of the weights. The prior function variance is
            ``tau^2 sf^2``; tau is not fitted (sf carries the scale).
        noise_std_floor: lower bound of the fitted noise std (normalised units).
        normalize_targets: standardise targets; off, targets are used as given (for
            hand-set hyperparameters in raw units).
        center_targets: with ``normalize_targets``, subtract the targets' mean (the prior mean
            is then the data's mean); False: divide by their root mean square only (the prior
            mean is zero in raw units). None (default): centre exactly when standardising;
            True with ``normalize_targets=False`` is refused (raw targets are never centred).
        max_lengthscale: soft bound on the fitted length-scales relative to the input std
            (and ``1 / max_lengthscale`` below), see :meth:`hyperparameter_penalty`; None: none.
        max_snr: soft bound on the fitted signal-to-noise ratio ``tau sf / sigma`` (and
            ``tau sl / sigma``); None: none.
        linear: append the standardised inputs to the features (module docstring); the
            posterior then has ``feature_dim = num_features + in_dim`` weights per group.
        linear_std: initial (or fixed) ``sl``, the linear part's amplitude.
        seed: seed of the random features (drawn once, stored as buffers).
    """

    def __init__(
        self,
        in_dim: int,
        out_dim: int,
        num_features: int = 50,
        *,
        shared_covariance: bool = False,
        delta: bool = False,
        kernel: str = "se",
        feature_sampling: str = "iid",
        lengthscale: float = 1.0,
        signal_std: float = 1.0,
        noise_std: float = 0.1,
        prior_std: float = 1.0,
        noise_std_floor: float = 1e-3,
        normalize_targets: bool = True,
        center_targets: bool | None = None,
        max_lengthscale: float | None = 100.0,
        max_snr: float | None = 500.0,
        linear: bool = False,
        linear_std: float = 1.0,
        seed: int = 0,
    ) -> None:
        super().__init__()
        for name, v in (("in_dim", in_dim), ("out_dim", out_dim), ("num_features", num_features)):
            if int(v) < 1:
                raise ValueError(f"{name} must be >= 1, received {v}")
        for name, v in (
            ("noise_std", noise_std),
            ("prior_std", prior_std),
            ("noise_std_floor", noise_std_floor),
            ("linear_std", linear_std),
        ):
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be finite and > 0, received {v}")
        for name, v in (("max_lengthscale", max_lengthscale), ("max_snr", max_snr)):
            if v is not None and not (math.isfinite(v) and v > 1):
                raise ValueError(f"{name} must be finite and > 1 (or None), received {v}")
        if noise_std <= noise_std_floor:
            raise ValueError(
                f"noise_std ({noise_std}) must exceed noise_std_floor ({noise_std_floor})"
            )
        if delta and out_dim > in_dim:
            raise ValueError(
                f"delta=True needs out_dim <= in_dim (targets y - x[..., :O]), received "
                f"out_dim={out_dim}, in_dim={in_dim}"
            )
        self.in_dim, self.out_dim = int(in_dim), int(out_dim)
        self.num_features = int(num_features)
        self.linear = bool(linear)
        self.feature_dim = self.num_features + (self.in_dim if self.linear else 0)
        self.shared_covariance = bool(shared_covariance)
        self.delta = bool(delta)
        self.normalize_targets = bool(normalize_targets)
        if center_targets and not normalize_targets:
            raise ValueError(
                "center_targets=True needs normalize_targets=True (raw targets are used as "
                "given, prior mean zero); drop center_targets or standardise the targets"
            )
        self.center_targets = (
            self.normalize_targets if center_targets is None else bool(center_targets)
        )
        self.noise_std_floor = float(noise_std_floor)
        self.max_lengthscale = None if max_lengthscale is None else float(max_lengthscale)
        self.max_snr = None if max_snr is None else float(max_snr)
        G = 1 if shared_covariance else self.out_dim
        self.num_groups = G
        self.targets_per_group = self.out_dim if shared_covariance else 1
        gen = torch.Generator().manual_seed(int(seed))
        self.features = RandomFourierFeatures(
            self.in_dim,
            self.num_features,
            lengthscale=lengthscale,
            signal_std=signal_std,
            kernel=kernel,
            batch_shape=(G,),
            generator=gen,
            sampling=feature_sampling,
        )
        if self.linear:
            self.log_linear_std = nn.Parameter(
                torch.full((G,), math.log(linear_std), dtype=torch.float64)
            )
        excess = noise_std**2 - noise_std_floor**2
        self.log_noise_excess = nn.Parameter(
            torch.full((G,), 0.5 * math.log(excess), dtype=torch.float64)
        )
        self.register_buffer(
            "prior_var", torch.full((G,), float(prior_std) ** 2, dtype=torch.float64)
        )
        self.register_buffer("x_mean", torch.zeros(self.in_dim, dtype=torch.float64))
        self.register_buffer("x_std", torch.ones(self.in_dim, dtype=torch.float64))
        self.register_buffer("y_mean", torch.zeros(self.out_dim, dtype=torch.float64))
        self.register_buffer("y_std", torch.ones(self.out_dim, dtype=torch.float64))
        self.posterior: blr.BLRPosterior | None = None

    # ------------------------------------------------------------------ hyperparameters
    @property
    def noise_var(self) -> Tensor:
        """``(G,)`` noise variance in normalised target units, >= ``noise_std_floor^2``."""
        return self.noise_std_floor**2 + torch.exp(2 * self.log_noise_excess)

    def hyperparameter_penalty(self) -> Tensor:
        """Soft bounds on the hyperparameters, added to the negative LML when fitting.

        ``sum_i (log l_i / log l_max)^p + sum_g (log(tau sf / sigma) / log snr_max)^p``, p = 30:
        about 0 inside the bounds, a steep wall beyond them (PILCO's "hypCurb", Deisenroth &
        Rasmussen 2011, with its defaults l_max = 100 input stds, snr_max = 500). Without it the
        LML can run off to a degenerate optimum: on Pendulum's quadratic reward (seed 6, two
        episodes) it chose sf = 3e5 with l = 3e8 and 50 on cos and sin, near-polynomial features
        that fit the data and predicted +2700 per step at an unvisited corner of the state box,
        where the true reward is about -13 (results/oneoff/pendulum_offmanifold_seed6.txt).
        The thesis fits by LML alone (3.1) and does not discuss this.
        """
        p = 30
        pen = torch.zeros((), dtype=torch.float64)
        if self.max_lengthscale is not None:
            log_l = self.features.log_lengthscale
            pen = pen + (log_l / math.log(self.max_lengthscale)).pow(p).sum()
        if self.max_snr is not None:
            log_snr = (
                self.features.log_signal_std
                + 0.5 * self.prior_var.log()
                - 0.5 * self.noise_var.log()
            )
            pen = pen + (log_snr / math.log(self.max_snr)).pow(p).sum()
            if self.linear:
                log_snr = (
                    self.log_linear_std + 0.5 * self.prior_var.log() - 0.5 * self.noise_var.log()
                )
                pen = pen + (log_snr / math.log(self.max_snr)).pow(p).sum()
        return pen

    # ------------------------------------------------------------------ transforms
    def _check_x(self, x: Tensor, name: str = "x") -> Tensor:
        x = torch.as_tensor(x)
        if x.dim() < 1 or x.shape[-1] != self.in_dim:
            raise ValueError(
                f"{name} must be (..., in_dim={self.in_dim}), received shape {tuple(x.shape)}"
            )
        return x

    def normalize_inputs(self, x: Tensor) -> Tensor:
        return (x - self.x_mean.to(x.dtype)) / self.x_std.to(x.dtype)

    def targets(self, x: Tensor, y: Tensor) -> Tensor:
        """Normalised targets ``(..., O)`` of raw outputs ``y`` at inputs ``x``."""
        t = y - x[..., : self.out_dim] if self.delta else y
        return (t - self.y_mean.to(t.dtype)) / self.y_std.to(t.dtype)

    def outputs(self, x: Tensor, t: Tensor) -> Tensor:
        """Inverse of :meth:`targets`: raw outputs from normalised targets ``t (..., O)``."""
        y = t * self.y_std.to(t.dtype) + self.y_mean.to(t.dtype)
        return y + x[..., : self.out_dim] if self.delta else y

    def grouped(self, t: Tensor) -> Tensor:
        """``(..., O) -> (G, ..., M)``: the layout of posterior target columns."""
        if self.shared_covariance:
            return t.unsqueeze(0)
        return t.movedim(-1, 0).unsqueeze(-1)

    def ungrouped(self, t: Tensor) -> Tensor:
        """``(G, ..., M) -> (..., O)``; inverse of :meth:`grouped`."""
        if self.shared_covariance:
            return t.squeeze(0)
        return t.squeeze(-1).movedim(0, -1)

    @property
    def linear_scale(self) -> Tensor:
        """``(G,)`` factor of the linear features, ``sl / sqrt(in_dim)`` (``linear=True``)."""
        return self.log_linear_std.exp() / math.sqrt(self.in_dim)

    def phi(self, x_norm: Tensor) -> Tensor:
        """Features of normalised inputs: ``(..., in_dim) -> (G, ..., feature_dim)``, the
        random features then (``linear=True``) the scaled inputs."""
        lead = x_norm.shape[:-1]
        flat_x = x_norm.reshape(-1, self.in_dim)
        flat = self.features(flat_x)  # (G, N, D)
        if self.linear:
            lin = self.linear_scale[:, None, None] * flat_x.to(flat.dtype)  # (G, N, in_dim)
            flat = torch.cat([flat, lin], -1)
        return flat.reshape(self.num_groups, *lead, self.feature_dim)

    # ------------------------------------------------------------------ fitting
    def _posterior(self, xn: Tensor, tn: Tensor) -> blr.BLRPosterior:
        phi = self.phi(xn)  # (G, N, D)
        return blr.fit_posterior(phi, self.grouped(tn), self.noise_var, self.prior_var)

    def fit(
        self,
        x: Tensor,
        y: Tensor,
        *,
        fit_hyperparameters: bool = True,
        iterations: int = 100,
    ) -> FitResult:
        """Fit normalisation, hyperparameters (optional) and the posterior to ``x (N, in_dim)``,
        ``y (N, O)``.

        ``iterations`` bounds the L-BFGS iterations. The search starts from the current
        hyperparameters (a warm start when refitting).
        """
        x = self._check_x(x)
        y = torch.as_tensor(y)
        if x.dim() != 2:
            raise ValueError(f"x must be (N, in_dim={self.in_dim}), received {tuple(x.shape)}")
        if y.dim() != 2 or y.shape != (x.shape[0], self.out_dim):
            raise ValueError(
                f"y must be (N={x.shape[0]}, O={self.out_dim}), received shape {tuple(y.shape)}"
            )
        if x.shape[0] < 1:
            raise ValueError("x and y must hold at least one data point, received N = 0")
        if iterations < 0:
            raise ValueError(f"iterations must be >= 0, received {iterations}")
        blr._check_finite("x", x)
        blr._check_finite("y", y)
        x = x.to(torch.float64)
        y = y.to(torch.float64)
        with torch.no_grad():
            self.x_mean.copy_(x.mean(0))
            self.x_std.copy_(_safe_std(x))
            t = y - x[:, : self.out_dim] if self.delta else y
            if self.normalize_targets and self.center_targets:
                self.y_mean.copy_(t.mean(0))
                self.y_std.copy_(_safe_std(t))
            elif self.normalize_targets:  # scaled, not centred: the prior mean stays zero
                self.y_std.copy_(_safe_rms(t))
        xn = self.normalize_inputs(x)
        tn = self.targets(x, y)
        n_points = x.shape[0] * self.out_dim

        params = [
            self.features.log_lengthscale,
            self.features.log_signal_std,
            self.log_noise_excess,
        ] + ([self.log_linear_std] if self.linear else [])
        if fit_hyperparameters and iterations > 0:
            self._lbfgs(params, xn, tn, iterations)
        with torch.no_grad():
            self.posterior = self._posterior(xn, tn)
            nll = float(-blr.log_marginal_likelihood(self.posterior).sum()) / n_points
        return FitResult(nll, iterations if fit_hyperparameters else 0)

    def _lbfgs(self, params: list[nn.Parameter], xn: Tensor, tn: Tensor, iters: int) -> float:
        """Minimise the negative LML plus :meth:`hyperparameter_penalty` with L-BFGS (strong
        Wolfe line search); returns its value.

        If the search runs into non-finite values the parameters it started from are kept.
        """
        start = [p.detach().clone() for p in params]
        scale = 1.0 / tn.numel()
        opt = torch.optim.LBFGS(
            params,
            lr=1.0,
            max_iter=iters,
            history_size=20,
            line_search_fn="strong_wolfe",
            tolerance_grad=1e-7,
            tolerance_change=1e-10,
        )

        def closure() -> Tensor:
            opt.zero_grad()
            nlml = -blr.log_marginal_likelihood(self._posterior(xn, tn)).sum()
            loss = (nlml + self.hyperparameter_penalty()) * scale
            if torch.isfinite(loss):
                loss.backward()
            return loss

        try:
            opt.step(closure)
        except ValueError:  # a Cholesky that failed even with jitter, far from the optimum
            pass
        with torch.no_grad():
            try:
                final = float(
                    -blr.log_marginal_likelihood(self._posterior(xn, tn)).sum()
                    + self.hyperparameter_penalty()
                )
            except ValueError:
                final = math.inf
            if not math.isfinite(final):
                for p, s0 in zip(params, start):
                    p.copy_(s0)
                final = float(
                    -blr.log_marginal_likelihood(self._posterior(xn, tn)).sum()
                    + self.hyperparameter_penalty()
                )
        return final

    @torch.no_grad()
    def negative_log_likelihood(self, x: Tensor, y: Tensor) -> float:
        """Mean negative log predictive density of held-out ``(x, y)`` in normalised units."""
        mean, var = self.predict_normalized(
            self.normalize_inputs(torch.as_tensor(x, dtype=torch.float64))
        )
        t = self.targets(
            torch.as_tensor(x, dtype=torch.float64), torch.as_tensor(y, dtype=torch.float64)
        )
        return float((0.5 * (math.log(2 * math.pi) + var.log() + (t - mean) ** 2 / var)).mean())

    # ------------------------------------------------------------------ prediction
    def _require_posterior(self) -> blr.BLRPosterior:
        if self.posterior is None:
            raise RuntimeError("the regressor has no posterior yet: call fit(x, y) first")
        return self.posterior

    def predict_normalized(
        self, xn: Tensor, *, include_noise: bool = True
    ) -> tuple[Tensor, Tensor]:
        """Mean and variance ``(N, O)`` of normalised targets at normalised inputs ``(N, in)``."""
        post = self._require_posterior()
        mean, var = blr.predict(post, self.phi(xn), include_noise=include_noise)
        var = var.unsqueeze(-1).expand(mean.shape)  # shared covariance: one variance, M columns
        return self.ungrouped(mean), self.ungrouped(var)

    @torch.no_grad()
    def predict(self, x: Tensor, *, include_noise: bool = True) -> tuple[Tensor, Tensor]:
        """Predictive mean and variance of the raw outputs ``(..., O)`` at ``x (..., in_dim)``."""
        x = self._check_x(x)
        blr._check_finite("x", x)
        lead = x.shape[:-1]
        x2 = x.reshape(-1, self.in_dim).to(torch.float64)
        mean_n, var_n = self.predict_normalized(
            self.normalize_inputs(x2), include_noise=include_noise
        )
        mean = self.outputs(x2, mean_n)
        var = var_n * self.y_std.pow(2)
        return mean.reshape(*lead, self.out_dim), var.reshape(*lead, self.out_dim)

    def redrawn(self, seed: int) -> BLRRegressor:
        """A copy with fresh random features drawn from ``seed`` (the same kernel,
        hyperparameters, bounds and normalisation) and no posterior: another Monte Carlo
        approximation of the same GP, to be fitted with ``fit_hyperparameters=False``
        (``BPSConfig.feature_draws``)."""
        posterior, self.posterior = self.posterior, None
        try:
            copy = deepcopy(self)
        finally:
            self.posterior = posterior
        copy.features.redraw_(torch.Generator().manual_seed(int(seed)))
        return copy

    # ------------------------------------------------------------------ state
    def get_extra_state(self) -> dict:
        return {} if self.posterior is None else {"posterior": self.posterior.state_dict()}

    def set_extra_state(self, state: dict) -> None:
        if state and "posterior" in state:
            self.posterior = blr.BLRPosterior.from_state_dict(state["posterior"])
        else:
            self.posterior = None


def _safe_rms(t: Tensor) -> Tensor:
    """Root mean square per column, 1 where the column is all zeros."""
    rms = t.square().mean(0).sqrt()
    return torch.where(rms > 0, rms, torch.ones_like(rms))


def _safe_std(t: Tensor) -> Tensor:
    std = t.std(0, unbiased=False) if t.shape[0] > 1 else torch.ones_like(t[0])
    return torch.where(std > 1e-8 * (1 + t.abs().max(0).values), std, torch.ones_like(std))
