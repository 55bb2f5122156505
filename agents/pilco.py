"""PILCOAgent: the PILCO baseline of thesis 4.3 (Deisenroth & Rasmussen 2011) on our harness.

Per epoch: fit one exact GP per state dim on delta targets (:mod:`agents.pilco_gp`), propagate
the start-state Gaussian through controller and GP by moment matching for H steps, minimise the
summed expected saturating cost by L-BFGS on its analytic gradients (autograd through the
closed forms), run one real episode, evaluate. Written in torch, not adapted from torchrl (see
:mod:`agents.pilco_gp` for why).

The env's own reward is what :func:`bayes_policy_search.evaluation.evaluate` measures; the
saturating cost ``1 - exp(-|W (x - x*)|^2 / (2 w^2))`` of the task (``Task.target_state``,
``cost_weights``, ``cost_width``) is only PILCO's objective.

Dimension names: S state dim, A action dim, N data points, H horizon, M basis functions.
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import gymnasium
import numpy as np
import torch
from torch import Tensor

from agents import persistence
from agents.pilco_control import RBFController, expected_saturating_cost
from agents.pilco_gp import SEGaussianProcess
from bayes_policy_search.envs.registry import check_env_spaces
from bayes_policy_search.evaluation import EVAL_SEED_OFFSET, evaluate, run_episode
from bayes_policy_search.logger import Logger
from bayes_policy_search.tasks import Task, get_task
from bayes_policy_search.validation import as_device

__all__ = [
    "PILCO_CONFIGS",
    "PILCOAgent",
    "PILCOBaseAgent",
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


def _generator(seq: np.random.SeedSequence) -> torch.Generator:
    return torch.Generator().manual_seed(int(seq.generate_state(1, np.uint64)[0] >> 1))


class PILCOBaseAgent:
    """What PILCO and deep PILCO share: task and cost resolution, the separate evaluation env,
    the RBF controller, data, the learn loop, the SB3 surface and persistence.

    Subclasses set ``config_class`` and ``default_configs`` and implement :meth:`_new_model`,
    :meth:`_fit_model`, :meth:`_optimise_policy`, :meth:`_model_state` and
    :meth:`_load_model_state`.
    """

    config_class: ClassVar[type] = PILCOConfig
    default_configs: ClassVar[dict[str, Any]] = PILCO_CONFIGS
    batched_episodes = True
    """``predict`` takes (n, S) observations: :func:`evaluate` may run episodes in lockstep"""

    def __init__(
        self,
        env: str | gymnasium.Env,
        config: Any = None,
        *,
        seed: int = 0,
        device: str = "cpu",
        tensorboard_log: str | os.PathLike | None = None,
        target_state: Any = None,
        cost_weights: Any = None,
        cost_width: float | None = None,
    ) -> None:
        name = type(self).__name__
        if isinstance(env, str):
            self.task = get_task(env)
            self.env = self.task.make_env()
        else:
            check_env_spaces(env)
            self.task = Task.from_env(env)
            self.env = self.task.wrap(env)
        if not self.task.can_make_env:
            raise ValueError(
                f"{name}: cannot build a separate evaluation env for {self.task.env_id!r} (no "
                f"gymnasium id or spec); register the env and pass its id, or give it a spec"
            )
        self.eval_env = self.task.make_env()
        self.S, self.A = check_env_spaces(self.env)
        self.env_id = self.task.env_id
        if config is None:
            config = self.default_configs.get(self.env_id, self.config_class())
        if not isinstance(config, self.config_class):
            raise ValueError(
                f"{name}: config must be a {self.config_class.__name__}, received "
                f"{type(config).__name__}"
            )
        self.config = config
        self.seed = int(seed)
        self.device = as_device(device)
        if self.device.type != "cpu":  # never ignore the argument: say so
            raise ValueError(
                f"{type(self).__name__} runs on the CPU only (device={device!r}); pass device='cpu'"
            )
        self.target_state, self.cost_weights, self.cost_width = self._cost(
            target_state, cost_weights, cost_width
        )
        space = self.env.action_space
        self.action_low = np.asarray(space.low, dtype=np.float64)
        self.action_high = np.asarray(space.high, dtype=np.float64)
        streams = np.random.SeedSequence(self.seed).spawn(4)
        self._gen_start, self._gen_model, self._gen_policy, self._gen_rollout = map(
            _generator, streams
        )
        self.X = torch.zeros(0, self.S + self.A, dtype=torch.float64)  # (N, S + A) [s, a]
        self.Y = torch.zeros(0, self.S, dtype=torch.float64)  # (N, S) s' - s
        self.x0 = torch.zeros(0, self.S, dtype=torch.float64)  # initial states seen
        self.controller = self._new_controller()
        self.num_episodes, self.env_steps = 0, 0
        self.history: list[dict[str, Any]] = []
        self.tensorboard_log = tensorboard_log
        self.logger = Logger(tensorboard_log) if tensorboard_log is not None else None
        self.model: Any = self._new_model()

    def _new_model(self) -> Any:
        """The dynamics model before any data (subclasses: None or an untrained network)."""
        raise NotImplementedError

    # ------------------------------------------------------------------ set-up
    def _cost(self, target: Any, weights: Any, width: float | None) -> tuple[Tensor, Tensor, float]:
        name, S = type(self).__name__, self.S
        target = self.task.target_state if target is None else target
        if target is None:
            raise ValueError(
                f"{name}: no target state known for {self.env_id!r}; pass target_state=(S,) "
                f"(and cost_weights, cost_width) for the saturating cost"
            )
        weights = self.task.cost_weights if weights is None else weights
        weights = np.ones(S) if weights is None else weights
        width = self.task.cost_width if width is None else width
        t = torch.as_tensor(np.asarray(target, dtype=np.float64)).reshape(-1)
        w = torch.as_tensor(np.asarray(weights, dtype=np.float64)).reshape(-1)
        if t.shape != (S,) or w.shape != (S,):
            raise ValueError(
                f"{name}: target_state and cost_weights must have shape ({S},), received "
                f"{tuple(t.shape)} and {tuple(w.shape)}"
            )
        if not (torch.isfinite(t).all() and torch.isfinite(w).all()):
            raise ValueError(f"{name}: target_state and cost_weights must be finite")
        if not (math.isfinite(width) and width > 0):
            raise ValueError(f"{name}: cost_width must be a positive number, received {width}")
        return t, w, float(width)

    def _start_draws(self, P: int) -> Tensor:
        """(P, S) draws of the start distribution: the task's sampler, else the observed
        initial states (resampled), else the observation box (or N(0, I) where unbounded)."""
        if self.task.start_state_fn is not None:
            return self.task.start_state_fn(P, self._gen_start).double().reshape(P, self.S)
        if self.x0.shape[0] > 0:
            idx = torch.randint(self.x0.shape[0], (P,), generator=self._gen_start)
            return self.x0[idx]
        space = self.env.observation_space
        low = torch.as_tensor(np.asarray(space.low, dtype=np.float64))
        high = torch.as_tensor(np.asarray(space.high, dtype=np.float64))
        z = torch.randn(P, self.S, generator=self._gen_start, dtype=torch.float64)
        u = torch.rand(P, self.S, generator=self._gen_start, dtype=torch.float64)
        box = torch.isfinite(low) & torch.isfinite(high)
        return torch.where(box, low + u * (high - low), z)

    def _new_controller(self, from_data: bool = False) -> RBFController:
        """A fresh RBF controller: centres at draws of the start distribution, or with
        ``from_data`` at states seen so far (random rows) with their std as length-scales; the
        latter starts the first policy search (it found far better controllers on Pendulum:
        the seen velocities span ~4x the start ones)."""
        M = self.config.basis_functions
        if from_data and self.X.shape[0] > 1:
            states = self.X[:, : self.S]
            N = states.shape[0]
            if N >= M:
                idx = torch.randperm(N, generator=self._gen_policy)[:M]
            else:
                idx = torch.randint(N, (M,), generator=self._gen_policy)
            centers, ls = states[idx], states.std(0).clamp_min(1e-3)
        else:
            centers = self._start_draws(M)
            ls = centers.std(0).clamp_min(0.1) if M > 1 else torch.ones(self.S, dtype=torch.float64)
        return RBFController(
            self.S,
            self.A,
            M,
            self.action_low,
            self.action_high,
            centers=centers,
            lengthscales=ls,
            generator=self._gen_policy,
        )

    # ------------------------------------------------------------------ subclass hooks
    def _fit_model(self) -> dict[str, float]:
        raise NotImplementedError

    def _optimise_policy(self) -> dict[str, float]:
        raise NotImplementedError

    def _model_state(self) -> Any:
        raise NotImplementedError

    def _load_model_state(self, state: Any) -> None:
        raise NotImplementedError

    # ------------------------------------------------------------------ learning
    def _episode_seed(self, episode: int) -> int:
        """Reset seed of training episode ``episode`` (1-based): below the evaluation seeds."""
        state = np.random.SeedSequence([self.seed, episode]).generate_state(1)[0]
        return int(state) % EVAL_SEED_OFFSET

    def _add_data(self, obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray) -> None:
        s = torch.as_tensor(obs, dtype=torch.float64)
        a = torch.as_tensor(actions, dtype=torch.float64).reshape(-1, self.A)
        s2 = torch.as_tensor(next_obs, dtype=torch.float64)
        self.X = torch.cat([self.X, torch.cat([s, a], -1)])
        self.Y = torch.cat([self.Y, s2 - s])
        self.x0 = torch.cat([self.x0, s[:1]])

    def learn(
        self, episodes: int | None = None, *, checkpoint_dir: str | os.PathLike | None = None
    ) -> PILCOBaseAgent:
        """Run real episodes until ``episodes`` in total (default ``config.episodes``): the
        random ones first, then per episode fit the model, optimise the controller, run it once
        and evaluate it on the separate evaluation env. With ``checkpoint_dir``, a checkpoint
        before the first episode and after every episode (:meth:`checkpoint`). Returns self."""
        c = self.config
        total = c.episodes if episodes is None else int(episodes)
        if total < 1:
            raise ValueError(f"learn: episodes must be >= 1, received {episodes}")
        if checkpoint_dir is not None and self.num_episodes == 0:
            self.checkpoint(checkpoint_dir)  # the first (random) episode is resumable too
        while self.num_episodes < total:
            t0 = time.perf_counter()
            episode = self.num_episodes + 1
            info: dict[str, Any] = {}
            random = episode <= c.random_episodes
            if not random:
                if self.num_episodes == c.random_episodes:
                    self.controller = self._new_controller(from_data=True)
                info.update(self._fit_model())
                info.update(self._optimise_policy())
            rng = np.random.RandomState(self._episode_seed(episode)) if random else None
            ep = run_episode(
                self.env,
                self,
                seed=self._episode_seed(episode),
                max_steps=c.max_episode_steps,
                random_actions=rng,
            )
            self._add_data(ep.observations, ep.actions, ep.next_observations)
            self.num_episodes, self.env_steps = episode, self.env_steps + ep.steps
            row: dict[str, Any] = {
                "episode": episode,
                "return": float(ep.total_return),
                "steps": int(ep.steps),
                "env_steps": int(self.env_steps),
                "random": bool(random),
            }
            row.update({k: float(v) for k, v in info.items()})
            if c.eval_episodes > 0:
                row["eval/mean_return"] = evaluate(
                    self, self.eval_env, episodes=c.eval_episodes, max_steps=c.max_episode_steps
                ).mean
            row["rollout/episode_return"] = row["return"]
            row["time/episode_s"] = time.perf_counter() - t0
            self.history.append(row)
            if self.logger is not None:
                self.logger.episode(episode, row, env_steps=self.env_steps)
            if checkpoint_dir is not None:
                self.checkpoint(checkpoint_dir)
        if self.logger is not None:
            self.logger.flush()
        return self

    # ------------------------------------------------------------------ SB3 surface
    def predict(
        self,
        observation: Any,
        state: Any = None,
        episode_start: Any = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, Any]:
        """The controller's action for ``observation`` (S,) or (n, S): returns ((A,) or (n, A),
        ``state`` unchanged). The policy is deterministic; ``deterministic`` is accepted for
        the SB3 surface."""
        obs = np.asarray(observation, dtype=np.float64)
        if obs.ndim not in (1, 2) or obs.shape[-1] != self.S:
            raise ValueError(
                f"{type(self).__name__}.predict: observation must have shape ({self.S},) or "
                f"(n, {self.S}), received {obs.shape}"
            )
        if not np.all(np.isfinite(obs)):
            raise ValueError(
                f"{type(self).__name__}.predict: observation has NaN/inf entries ({obs!r}); "
                f"pass finite observations"
            )
        with torch.no_grad():
            u = self.controller(torch.from_numpy(obs.reshape(-1, self.S))).numpy()
        u = np.clip(u, self.action_low, self.action_high).astype(self.env.action_space.dtype)
        return (u[0] if obs.ndim == 1 else u), state

    # ------------------------------------------------------------------ persistence
    def save(self, path: str | os.PathLike) -> None:
        """Write the agent atomically in the checksummed format of :mod:`agents.persistence`
        (plain tensors and containers, ``torch.load(weights_only=True)`` reads the payload):
        env id and spaces, config, cost, controller, model, data, history, generator states."""
        state = {
            **persistence.common_fields(self, self.env_id, (self.S, self.A)),
            "config": dataclasses.asdict(self.config),
            "num_episodes": self.num_episodes,
            "env_steps": self.env_steps,
            "cost": {
                "target_state": self.target_state,
                "cost_weights": self.cost_weights,
                "cost_width": self.cost_width,
            },
            "controller": self.controller.state_dict(),
            "model": self._model_state(),
            "data": {"X": self.X, "Y": self.Y, "x0": self.x0},
            "history": [dict(r) for r in self.history],
            "generators": [g.get_state() for g in self._generators()],
        }
        persistence.atomic_save(state, Path(path))

    def _generators(self) -> tuple[torch.Generator, ...]:
        return self._gen_start, self._gen_model, self._gen_policy, self._gen_rollout

    def checkpoint(self, directory: str | os.PathLike) -> Path:
        """Save to ``directory/checkpoint.pt``, keeping the previous one as a fallback."""
        return persistence.checkpoint(self, Path(directory))

    @classmethod
    def load(
        cls, path: str | os.PathLike, env: str | gymnasium.Env | None = None, **kwargs: Any
    ) -> PILCOBaseAgent:
        """Rebuild an agent saved by :meth:`save` (on ``env``, default a new env of the saved
        id). A truncated, corrupt or inconsistent file, another agent kind's, or an env of
        another id or spaces is a ValueError."""
        path = Path(path)
        state = persistence.read_checkpoint(path)
        if state.get("agent") != cls.__name__:
            raise ValueError(
                f"{cls.__name__}.load: {os.fspath(path)!r} is not a {cls.__name__} checkpoint "
                f"(found {state.get('agent')!r}); load it with the class that saved it"
            )
        saved_id = state.get("env_id")
        if env is not None:
            env_id = get_task(env).env_id if isinstance(env, str) else Task.from_env(env).env_id
            if env_id != saved_id:
                raise ValueError(
                    f"{path} is for {saved_id!r}, received an env of {env_id!r}; pass env=None "
                    f"(a new env of the saved id) or an env of {saved_id!r}"
                )
        with persistence.describing(path):
            cost = state["cost"]
            agent = cls(
                env if env is not None else saved_id,
                cls.config_class(**state["config"]),
                seed=state["seed"],
                target_state=cost["target_state"].numpy(),
                cost_weights=cost["cost_weights"].numpy(),
                cost_width=cost["cost_width"],
                **kwargs,
            )
            agent.controller.load_state_dict(state["controller"])
            agent._load_model_state(state["model"])
            agent.X, agent.Y, agent.x0 = (state["data"][k] for k in ("X", "Y", "x0"))
            agent.history = [dict(r) for r in state["history"]]
            agent.num_episodes = int(state["num_episodes"])
            agent.env_steps = int(state["env_steps"])
            for g, g_state in zip(agent._generators(), state["generators"]):
                g.set_state(g_state)
            spaces = state["spaces"]
        persistence.check_spaces(path, spaces, (agent.S, agent.A))
        persistence.check_config_hash(path, state["config"], state["config_hash"])
        persistence.check_episodes(path, agent.num_episodes, agent.x0.shape[0])
        persistence.check_episodes(path, agent.num_episodes, len(agent.history), "history rows")
        persistence.reopen_logger(agent, agent.env_steps)
        return agent

    @classmethod
    def resume(cls, directory: str | os.PathLike, **kwargs: Any) -> PILCOBaseAgent:
        """Load the newest readable checkpoint in ``directory`` (``checkpoint.pt``, else
        ``checkpoint.prev.pt`` with a RuntimeWarning naming it); ``kwargs`` go to :meth:`load`."""
        return persistence.resume(cls, Path(directory), **kwargs)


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
