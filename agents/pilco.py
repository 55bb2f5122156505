"""PILCOAgent: the PILCO baseline of thesis 4.3 (Deisenroth & Rasmussen 2011) on our harness.

Per epoch: fit one exact GP per state dim on delta targets (:mod:`agents.pilco_gp`), propagate
the start-state Gaussian through controller and GP by moment matching for H steps, minimise the
summed expected saturating cost by L-BFGS on its analytic gradients (autograd through the
closed forms), run one real episode, evaluate. Written in torch, not adapted from torchrl (see
:mod:`agents.pilco_gp` for why). This module is the PILCO-specific part: its config, the GP
fit, the start Gaussians, the moment-matched rollout and the L-BFGS policy search; the loop,
data, evaluation and persistence it shares with deep PILCO are :mod:`agents.pilco_base`.

The env's own reward is what :func:`bayes_policy_search.evaluation.evaluate` measures; the
saturating cost ``1 - exp(-|W (x - x*)|^2 / (2 w^2))`` of the task (``Task.target_state``,
``cost_weights``, ``cost_width``) is only PILCO's objective.

Dimension names: S state dim, A action dim, N data points, H horizon, M basis functions.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from agents.pilco_base import PILCOBaseAgent
from agents.pilco_control import RBFController, expected_saturating_cost
from agents.pilco_gp import SEGaussianProcess

__all__ = [
    "PILCO_CONFIGS",
    "PILCOAgent",
    "PILCOConfig",
    "minimise_lbfgs",
    "moment_matched_rollout",
    "pilco_config",
]

_SUBSETS = ("greedy", "random")


@dataclass(frozen=True)
class PILCOConfig:
    """Settings of :class:`PILCOAgent` (defaults: Pendulum-v1's, see :data:`PILCO_CONFIGS`)."""

    episodes: int = 6
    """real episodes :meth:`PILCOAgent.learn` runs in total, the random ones included"""
    random_episodes: int = 1
    """first episodes with uniform random actions (the GP's first data)"""
    horizon: int = 60
    """H: steps of the moment-matched rollout the controller is optimised over"""
    gamma: float = 1.0
    """discount of the expected cost per rollout step"""
    basis_functions: int = 50
    """M: Gaussian basis functions of the RBF controller"""
    policy_iterations: int = 150
    """L-BFGS iterations of the controller per epoch (PILCO's line searches)"""
    gp_iterations: int = 100
    """L-BFGS iterations of the GP hyperparameters per epoch (warm-started from the last fit)"""
    max_data: int = 150
    """most training points the GP conditions on; with more data, a subset of this size"""
    subset: str = "greedy"
    """how that subset is chosen: "greedy" (pivoted Cholesky of the kernel) or "random" """
    start_samples: int = 1000
    """draws of the task's start-state distribution its Gaussian is fitted to"""
    start_var_floor: float = 1e-4
    """floor on the start Gaussian's variances (a single observed start has none)"""
    start_components: int = 4
    """B: 1 rolls out the start distribution as one Gaussian (PILCO); B > 1 averages the cost
    of B rollouts from B start draws (redrawn every epoch), each N(x_b, std^2 I)"""
    start_component_std: float = 0.1
    """std of each of those B start Gaussians"""
    eval_episodes: int = 10
    """evaluation episodes after every real episode (fixed seeds, separate env)"""
    max_episode_steps: int | None = None
    """cap on the steps of every real episode, training and evaluation; None: the env's own"""

    def __post_init__(self) -> None:
        for name in (
            "episodes",
            "random_episodes",
            "horizon",
            "basis_functions",
            "max_data",
            "start_components",
        ):
            if getattr(self, name) < 1:
                raise ValueError(f"PILCOConfig.{name} must be >= 1, received {getattr(self, name)}")
        if not self.start_component_std > 0:
            raise ValueError(
                f"PILCOConfig.start_component_std must be > 0, received {self.start_component_std}"
            )
        for name in ("policy_iterations", "gp_iterations", "eval_episodes"):
            if getattr(self, name) < 0:
                raise ValueError(f"PILCOConfig.{name} must be >= 0, received {getattr(self, name)}")
        if not 0.0 < self.gamma <= 1.0:
            raise ValueError(f"PILCOConfig.gamma must be in (0, 1], received {self.gamma}")
        if self.subset not in _SUBSETS:
            raise ValueError(
                f"PILCOConfig.subset must be one of {_SUBSETS}, received {self.subset!r}"
            )
        if self.max_episode_steps is not None and self.max_episode_steps < 1:
            raise ValueError(
                f"PILCOConfig.max_episode_steps must be >= 1 or None, received "
                f"{self.max_episode_steps}"
            )


PILCO_CONFIGS: dict[str, PILCOConfig] = {
    # dt = 0.05 s: H = 60 is 3 s, about one swing-up with |u| <= 2. The reset angle is uniform:
    # one Gaussian of it has its mean inside the (cos, sin) circle, so 4 start groups; L-BFGS
    # still improved a lot from 100 to 150 iterations; cost per step grows like B N^2
    "Pendulum-v1": PILCOConfig(),
    # the car needs ~100+ steps to reach the goal; a narrow reset: one start Gaussian
    "MountainCarContinuous-v0": PILCOConfig(
        horizon=120, basis_functions=30, start_components=1, max_data=300, policy_iterations=100
    ),
}
"""Per-task defaults (other ids get :class:`PILCOConfig`'s own)."""


def pilco_config(env_id: str, **overrides: Any) -> PILCOConfig:
    """The default :class:`PILCOConfig` of ``env_id`` with ``overrides`` (its fields)."""
    return dataclasses.replace(PILCO_CONFIGS.get(env_id, PILCOConfig()), **overrides)


class PILCOAgent(PILCOBaseAgent):
    """PILCO (Deisenroth & Rasmussen 2011): GP dynamics, moment-matched rollouts, an RBF
    controller optimised by L-BFGS on analytic gradients, the saturating cost.

    ``PILCOAgent(env, config=None, *, seed=0, device="cpu", tensorboard_log=None,
    target_state=None, cost_weights=None, cost_width=None)``: ``env`` a gymnasium id or env
    (the task's ``make_env`` builds the separate evaluation env); ``config`` None takes the
    per-task default of :data:`PILCO_CONFIGS`; the cost arguments override the task's. The
    model is fitted in float64 on the CPU (any other ``device`` is refused).
    """

    config_class = PILCOConfig
    default_configs = PILCO_CONFIGS

    def _new_model(self) -> SEGaussianProcess | None:
        return None  # the GP is fitted on the first data

    def _fit_model(self) -> dict[str, float]:
        c = self.config
        init = None
        if self.model is not None:
            init = (self.model.log_ls, self.model.log_sf, self.model.log_sn)
        self.model = SEGaussianProcess.fit(
            self.X,
            self.Y,
            iterations=c.gp_iterations,
            max_points=c.max_data,
            subset=c.subset,
            generator=self._gen_model,
            init=init,
        )
        return {"model/points": float(self.model.X.shape[0])}

    def start_gaussian(self) -> tuple[Tensor, Tensor]:
        """Mean (S,) and covariance (S, S) of the start states (see :meth:`_start_draws`)."""
        if self.task.start_state_fn is None and self.x0.shape[0] > 0:
            x = self.x0
        else:
            x = self._start_draws(self.config.start_samples)
        m = x.mean(0)
        S0 = (
            torch.cov(x.T).reshape(self.S, self.S)
            if x.shape[0] > 1
            else torch.zeros(self.S, self.S)
        )
        S0 = S0 + self.config.start_var_floor * torch.eye(self.S, dtype=torch.float64)
        return m, S0

    def start_distribution(self) -> tuple[Tensor, Tensor]:
        """The B start Gaussians of the rollouts: means (B, S), covariances (B, S, S) (see
        ``PILCOConfig.start_components``)."""
        B = self.config.start_components
        if B == 1:
            m0, S0 = self.start_gaussian()
            return m0[None], S0[None]
        m0 = self._start_draws(B)
        eye = torch.eye(self.S, dtype=torch.float64)
        return m0, (self.config.start_component_std**2 * eye).expand(B, -1, -1).clone()

    def rollout(self, m0: Tensor, S0: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Moment-matched rollouts of the controller through the GP (PILCO sec. 2.2).

        Args:
            m0: (B, S) or (S,) start means; S0: (B, S, S) or (S, S) start covariances.
        Returns:
            expected costs (H, B), state means (H, B, S), covariances (H, B, S, S) of steps
            1..H.
        """
        if self.model is None:
            raise ValueError("PILCOAgent.rollout: no model yet; call learn() first")
        m0, S0 = m0.double(), S0.double()
        if m0.ndim == 1:
            m0, S0 = m0[None], S0[None]
        if m0.shape[-1] != self.S or S0.shape != (m0.shape[0], self.S, self.S):
            raise ValueError(
                f"PILCOAgent.rollout: m0 must be (B, {self.S}) and S0 (B, {self.S}, {self.S}), "
                f"received {tuple(m0.shape)} and {tuple(S0.shape)}"
            )
        return moment_matched_rollout(
            self.model,
            self.controller,
            m0,
            S0,
            self.config.horizon,
            lambda m, S: expected_saturating_cost(
                m, S, self.target_state, self.cost_weights, self.cost_width
            ),
        )

    def _optimise_policy(self) -> dict[str, float]:
        c = self.config
        m0, S0 = self.start_distribution()
        discount = c.gamma ** torch.arange(1, c.horizon + 1, dtype=torch.float64)

        def objective() -> Tensor:
            costs, _, _ = self.rollout(m0, S0)  # (H, B)
            return (discount[:, None] * costs).sum(0).mean()

        loss = minimise_lbfgs(objective, list(self.controller.parameters()), c.policy_iterations)
        return {"train/expected_cost": loss}

    def _model_state(self) -> Any:
        return None if self.model is None else self.model.state_dict()

    def _load_model_state(self, state: Any) -> None:
        self.model = None if state is None else SEGaussianProcess.from_state_dict(state)


def moment_matched_rollout(
    model: SEGaussianProcess,
    controller: RBFController,
    m0: Tensor,
    S0: Tensor,
    horizon: int,
    cost: Any,
) -> tuple[Tensor, Tensor, Tensor]:
    """Propagate ``x_0 ~ N(m0, S0)`` through controller and GP dynamics (delta targets) by
    moment matching, H steps (PILCO sec. 2.2).

    Args:
        m0: (B, S); S0: (B, S, S); cost: ``(m (B, S), S (B, S, S)) -> (B,)`` expected cost.
    Returns:
        expected costs (H, B), means (H, B, S), covariances (H, B, S, S) of steps 1..H.
    """
    m, S = m0, S0
    Sd = m0.shape[-1]
    costs, means, covs = [], [], []
    for _ in range(horizon):
        mu, Su, Cxu = controller.moment_match(m, S)  # u ~ N(mu, Su), cov[x, u] = Cxu
        mt = torch.cat([m, mu], -1)  # joint p(x, u), PILCO sec. 2.2
        St = torch.cat([torch.cat([S, Cxu], -1), torch.cat([Cxu.transpose(-1, -2), Su], -1)], -2)
        mD, SD, CD = model.moment_match(mt, St)  # Delta moments and cov[(x, u), Delta]
        Cx = CD[:, :Sd]  # cov[x, Delta] (PILCO eq. 12)
        m = m + mD  # PILCO eq. 10
        S = S + SD + Cx + Cx.transpose(-1, -2)  # PILCO eq. 11
        S = 0.5 * (S + S.transpose(-1, -2))
        costs.append(cost(m, S))
        means.append(m)
        covs.append(S)
    return torch.stack(costs), torch.stack(means), torch.stack(covs)


def minimise_lbfgs(objective: Any, params: list[Tensor], iterations: int) -> float:
    """Minimise ``objective()`` over ``params`` by L-BFGS (strong Wolfe line search), keeping
    the best parameters seen (a failed Cholesky in a trial step ends the run there).
    Returns the best objective value."""
    best = {"loss": math.inf, "params": [p.detach().clone() for p in params]}
    if iterations <= 0:
        with torch.no_grad():
            return float(objective())
    opt = torch.optim.LBFGS(
        params, lr=1.0, max_iter=iterations, history_size=20, line_search_fn="strong_wolfe"
    )

    def closure() -> Tensor:
        opt.zero_grad()
        loss = objective()
        if not torch.isfinite(loss):
            return torch.tensor(math.inf, dtype=loss.dtype)
        loss.backward()
        if float(loss.detach()) < best["loss"]:
            best["loss"] = float(loss.detach())
            best["params"] = [p.detach().clone() for p in params]
        return loss

    try:
        opt.step(closure)
    except torch.linalg.LinAlgError:
        pass
    with torch.no_grad():
        for p, b in zip(params, best["params"]):
            p.copy_(b)
    return best["loss"]
