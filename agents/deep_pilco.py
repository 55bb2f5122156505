"""DeepPILCOAgent: deep PILCO (Gal, McAllister & Rasmussen 2016, "Improving PILCO with Bayesian
neural network dynamics models"), the second baseline of thesis 4.3, on our harness.

The GP of :class:`agents.pilco.PILCOAgent` is replaced by a dropout Bayesian neural network on
normalised delta targets; rollouts are K particles, each with its own dropout masks fixed for
the whole rollout (one sampled network per particle), and after every step the particles are
refitted by a Gaussian and redrawn from it (moment-matched resampling, Gal et al. sec. 3). The
saturating cost is averaged over particles; the RBF controller (:mod:`agents.pilco_control`) is
trained by Adam through the reparameterised rollouts.

Dimension names: S state dim, A action dim, N data points, H horizon, B start groups, K
particles per group, M basis functions.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn

from agents.pilco_base import PILCOBaseAgent
from agents.pilco_control import RBFController, saturating_cost

__all__ = [
    "DEEP_PILCO_CONFIGS",
    "DeepPILCOAgent",
    "DeepPILCOConfig",
    "DropoutBNN",
    "deep_pilco_config",
    "particle_rollout",
]


@dataclass(frozen=True)
class DeepPILCOConfig:
    """Settings of :class:`DeepPILCOAgent` (defaults: Pendulum-v1's)."""

    episodes: int = 6
    """real episodes :meth:`DeepPILCOAgent.learn` runs in total, the random ones included"""
    random_episodes: int = 1
    """first episodes with uniform random actions (the network's first data)"""
    horizon: int = 60
    """H: steps of the particle rollout the controller is optimised over"""
    gamma: float = 1.0
    """discount of the expected cost per rollout step"""
    basis_functions: int = 50
    """M: Gaussian basis functions of the RBF controller"""
    particles: int = 20
    """K: particles per start group, each with its own dropout masks"""
    start_components: int = 5
    """B: start groups, each starting at a draw of the start distribution (spread by
    ``start_component_std``) and resampled on its own; 1: K draws of the start distribution"""
    start_component_std: float = 0.1
    """std of each start group's particles around its draw (B > 1)"""
    hidden: tuple[int, ...] = (200, 200)
    """widths of the network's ReLU hidden layers"""
    dropout: float = 0.05
    """dropout probability of every hidden layer (training and rollouts)"""
    weight_decay: float = 1e-4
    """L2 penalty of Adam on the network's weights (the prior of the dropout posterior)"""
    model_steps: int = 2000
    """Adam steps on the network per epoch (continuing from the last fit)"""
    model_batch: int = 100
    """minibatch size of those steps"""
    model_lr: float = 1e-3
    """Adam learning rate of the network"""
    policy_steps: int = 300
    """Adam steps on the controller per epoch, each on fresh masks, starts and noise"""
    policy_lr: float = 1e-2
    """Adam learning rate of the controller"""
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
            "particles",
            "start_components",
            "model_batch",
        ):
            if getattr(self, name) < 1:
                raise ValueError(
                    f"DeepPILCOConfig.{name} must be >= 1, received {getattr(self, name)}"
                )
        for name in ("model_steps", "policy_steps", "eval_episodes"):
            if getattr(self, name) < 0:
                raise ValueError(
                    f"DeepPILCOConfig.{name} must be >= 0, received {getattr(self, name)}"
                )
        if self.particles < 2:
            raise ValueError(
                f"DeepPILCOConfig.particles must be >= 2 (a Gaussian is fitted to them), "
                f"received {self.particles}"
            )
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"DeepPILCOConfig.dropout must be in [0, 1), received {self.dropout}")
        if not 0.0 < self.gamma <= 1.0:
            raise ValueError(f"DeepPILCOConfig.gamma must be in (0, 1], received {self.gamma}")
        if not self.hidden or any(h < 1 for h in self.hidden):
            raise ValueError(
                f"DeepPILCOConfig.hidden must be positive widths, received {self.hidden}"
            )
        for name in ("start_component_std", "model_lr", "policy_lr"):
            if not getattr(self, name) > 0:
                raise ValueError(
                    f"DeepPILCOConfig.{name} must be > 0, received {getattr(self, name)}"
                )
        if self.weight_decay < 0:
            raise ValueError(
                f"DeepPILCOConfig.weight_decay must be >= 0, received {self.weight_decay}"
            )
        if self.max_episode_steps is not None and self.max_episode_steps < 1:
            raise ValueError(
                f"DeepPILCOConfig.max_episode_steps must be >= 1 or None, received "
                f"{self.max_episode_steps}"
            )
        object.__setattr__(self, "hidden", tuple(int(h) for h in self.hidden))


DEEP_PILCO_CONFIGS: dict[str, DeepPILCOConfig] = {
    "Pendulum-v1": DeepPILCOConfig(),
    # one start group: the reset distribution is narrow (position in [-0.6, -0.4], velocity 0)
    "MountainCarContinuous-v0": DeepPILCOConfig(
        horizon=120, basis_functions=30, start_components=1, particles=30
    ),
}
"""Per-task defaults (other ids get :class:`DeepPILCOConfig`'s own)."""


def deep_pilco_config(env_id: str, **overrides: Any) -> DeepPILCOConfig:
    """The default :class:`DeepPILCOConfig` of ``env_id`` with ``overrides`` (its fields)."""
    return dataclasses.replace(DEEP_PILCO_CONFIGS.get(env_id, DeepPILCOConfig()), **overrides)


class DropoutBNN(nn.Module):
    """Dropout network ``[s, a] -> s' - s`` (Gal & Ghahramani 2016, dropout as approximate
    Bayesian inference): ReLU hidden layers with dropout, inputs and targets normalised by the
    data's statistics, a learned homoscedastic noise std per output. float32 inside.

    Args:
        E: input dim (S + A); O: output dim (S); hidden: hidden widths; dropout: probability;
        generator: draws the initial weights (uniform, +-1/sqrt(fan_in)).
    """

    def __init__(
        self,
        E: int,
        O: int,
        hidden: Sequence[int],
        dropout: float,
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__()
        self.dropout = float(dropout)
        widths = [E, *hidden, O]
        self.layers = nn.ModuleList(nn.Linear(a, b) for a, b in itertools.pairwise(widths))
        with torch.no_grad():
            for layer in self.layers:
                bound = 1.0 / math.sqrt(layer.in_features)
                for p in (layer.weight, layer.bias):
                    p.copy_((2 * torch.rand(p.shape, generator=generator) - 1) * bound)
        self.log_noise = nn.Parameter(torch.full((O,), math.log(0.1)))  # normalised units
        self.register_buffer("in_mean", torch.zeros(E))
        self.register_buffer("in_std", torch.ones(E))
        self.register_buffer("out_mean", torch.zeros(O))
        self.register_buffer("out_std", torch.ones(O))

    @property
    def hidden(self) -> tuple[int, ...]:
        return tuple(layer.out_features for layer in self.layers[:-1])

    def sample_masks(self, shape: Sequence[int], generator: torch.Generator | None) -> list[Tensor]:
        """Dropout masks ``(*shape, h)`` per hidden layer, scaled by ``1 / (1 - p)``."""
        keep = 1.0 - self.dropout
        return [
            torch.bernoulli(torch.full((*shape, h), keep), generator=generator) / keep
            for h in self.hidden
        ]

    def forward(self, x: Tensor, masks: Sequence[Tensor] | None = None) -> Tensor:
        """Mean delta ``(..., O)`` of ``x`` (..., E) under the sampled networks ``masks`` (each
        broadcasting against ``(..., h)``); None: no dropout (the mean network)."""
        h = ((x.float() - self.in_mean) / self.in_std).float()
        for i, layer in enumerate(self.layers[:-1]):
            h = torch.relu(layer(h))
            if masks is not None:
                h = h * masks[i]
        out = self.layers[-1](h)
        return out * self.out_std + self.out_mean

    @property
    def noise_std(self) -> Tensor:
        """(O,) noise std in target units."""
        return torch.exp(self.log_noise) * self.out_std

    def fit(
        self,
        X: Tensor,
        Y: Tensor,
        *,
        steps: int,
        batch: int,
        lr: float,
        weight_decay: float,
        generator: torch.Generator | None,
    ) -> float:
        """Adam on the Gaussian negative log likelihood of the normalised targets, dropout on
        (fresh masks per row and step), L2 weight decay; normalisation statistics from (X, Y).

        Args:
            X: (N, E); Y: (N, O). Returns the mean loss of the last 10% of steps.
        """
        X, Y = X.float(), Y.float()
        with torch.no_grad():
            self.in_mean.copy_(X.mean(0))
            self.in_std.copy_(X.std(0).clamp_min(1e-6) if X.shape[0] > 1 else torch.ones_like(X[0]))
            self.out_mean.copy_(Y.mean(0))
            self.out_std.copy_(
                Y.std(0).clamp_min(1e-6) if Y.shape[0] > 1 else torch.ones_like(Y[0])
            )
        yn = (Y - self.out_mean) / self.out_std
        decay = [layer.weight for layer in self.layers]
        rest = [layer.bias for layer in self.layers] + [self.log_noise]
        opt = torch.optim.Adam(
            [{"params": decay, "weight_decay": weight_decay}, {"params": rest}], lr=lr
        )
        N = X.shape[0]
        tail: list[float] = []
        for step in range(steps):
            idx = torch.randint(N, (min(batch, N),), generator=generator)
            masks = self.sample_masks((idx.shape[0],), generator)
            pred = (self(X[idx], masks) - self.out_mean) / self.out_std
            var = torch.exp(2 * self.log_noise)
            loss = 0.5 * (((pred - yn[idx]) ** 2) / var + torch.log(var)).sum(-1).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            if step >= steps - max(1, steps // 10):
                tail.append(float(loss.detach()))
        return float(sum(tail) / len(tail)) if tail else math.nan


def particle_rollout(
    model: DropoutBNN,
    controller: RBFController,
    x0: Tensor,
    masks: Sequence[Tensor],
    eps: Tensor,
    z: Tensor,
    cost: Any,
) -> Tensor:
    """Deep PILCO's rollout: particles through the sampled networks, refitted by a Gaussian and
    redrawn after every step (moment-matched resampling, Gal et al. 2016 sec. 3).

    Args:
        x0: (B, K, S) start particles; masks: per hidden layer (B, K, h), fixed for the rollout;
        eps: (H, B, K, S) standard normal draws of the model noise; z: (H, B, K, S) standard
        normal draws of the resampling; cost: ``x (B, K, S) -> (B, K)``.
    Returns:
        (H, B) the particle-mean cost of every step and start group.
    """
    x = x0
    K = x0.shape[1]
    eye = torch.eye(x0.shape[-1], dtype=x0.dtype)
    costs = []
    for t in range(eps.shape[0]):
        u = controller(x)  # (B, K, A)
        delta = model(torch.cat([x, u], -1), masks).to(x.dtype)
        x_next = x + delta + model.noise_std.to(x.dtype) * eps[t]
        mu = x_next.mean(1, keepdim=True)  # (B, 1, S)
        d = x_next - mu
        cov = d.transpose(-1, -2) @ d / (K - 1) + 1e-8 * eye  # (B, S, S)
        L = torch.linalg.cholesky(cov)
        x = mu + z[t] @ L.transpose(-1, -2)  # redrawn from N(mu, cov), reparameterised
        costs.append(cost(x).mean(-1))
    return torch.stack(costs)


class DeepPILCOAgent(PILCOBaseAgent):
    """Deep PILCO: dropout BNN dynamics, particle rollouts with fixed masks and moment-matched
    resampling, the saturating cost, an RBF controller trained by Adam.

    ``DeepPILCOAgent(env, config=None, *, seed=0, device="cpu", tensorboard_log=None,
    target_state=None, cost_weights=None, cost_width=None)``, the surface of
    :class:`agents.pilco.PILCOAgent` (CPU only: any other ``device`` is refused).
    """

    config_class = DeepPILCOConfig
    default_configs = DEEP_PILCO_CONFIGS

    def _new_model(self) -> DropoutBNN:
        c = self.config
        return DropoutBNN(self.S + self.A, self.S, c.hidden, c.dropout, generator=self._gen_model)

    def _fit_model(self) -> dict[str, float]:
        c = self.config
        loss = self.model.fit(
            self.X,
            self.Y,
            steps=c.model_steps,
            batch=c.model_batch,
            lr=c.model_lr,
            weight_decay=c.weight_decay,
            generator=self._gen_model,
        )
        return {"model/train_nll": loss}

    def start_particles(self) -> Tensor:
        """(B, K, S) start particles (see ``DeepPILCOConfig.start_components``)."""
        c, g = self.config, self._gen_rollout
        B, K = c.start_components, c.particles
        if B == 1:
            return self._start_draws(K)[None]
        centres = self._start_draws(B)[:, None]  # (B, 1, S)
        noise = torch.randn(B, K, self.S, generator=g, dtype=torch.float64)
        return centres + c.start_component_std * noise

    def rollout(self) -> Tensor:
        """One particle rollout on fresh draws of starts, masks and noise: (H, B) costs."""
        c, g = self.config, self._gen_rollout
        x0 = self.start_particles()
        B, K = x0.shape[:2]
        masks = self.model.sample_masks((B, K), g)
        eps = torch.randn(c.horizon, B, K, self.S, generator=g, dtype=torch.float64)
        z = torch.randn(c.horizon, B, K, self.S, generator=g, dtype=torch.float64)
        return particle_rollout(
            self.model,
            self.controller,
            x0,
            masks,
            eps,
            z,
            lambda x: saturating_cost(x, self.target_state, self.cost_weights, self.cost_width),
        )

    def _optimise_policy(self) -> dict[str, float]:
        c = self.config
        discount = c.gamma ** torch.arange(1, c.horizon + 1, dtype=torch.float64)
        params = list(self.controller.parameters())
        opt = torch.optim.Adam(params, lr=c.policy_lr)
        for p in self.model.parameters():
            p.requires_grad_(False)
        tail: list[float] = []
        try:
            for step in range(c.policy_steps):
                loss = (discount[:, None] * self.rollout()).sum(0).mean()
                opt.zero_grad()
                loss.backward()
                torch.nn.utils.clip_grad_norm_(params, 10.0)
                opt.step()
                if step >= c.policy_steps - max(1, c.policy_steps // 10):
                    tail.append(float(loss.detach()))
        finally:
            for p in self.model.parameters():
                p.requires_grad_(True)
        return {"train/expected_cost": float(sum(tail) / len(tail)) if tail else math.nan}

    def _model_state(self) -> Any:
        return self.model.state_dict()

    def _load_model_state(self, state: Any) -> None:
        self.model.load_state_dict(state)
