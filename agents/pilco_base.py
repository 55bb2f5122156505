"""PILCOBaseAgent: what the two PILCO baselines of thesis 4.3 share, on our harness.

:class:`agents.pilco.PILCOAgent` and :class:`agents.deep_pilco.DeepPILCOAgent` differ only in
the dynamics model and the policy search over it. Everything else is here: the task and its
saturating cost (``Task.target_state``, ``cost_weights``, ``cost_width``, or the arguments), the
separate evaluation env, the start distribution, the RBF controller (:mod:`agents.pilco_control`),
the transition data on delta targets, the learn loop (random episodes first, then per episode fit
the model, optimise the controller, run it once, evaluate), the SB3 surface and persistence
(:mod:`agents.persistence`).

Dimension names: S state dim, A action dim, N data points, M basis functions.
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from pathlib import Path
from typing import Any, ClassVar

import gymnasium
import numpy as np
import torch
from torch import Tensor

from agents import persistence
from agents.pilco_control import RBFController
from bayes_policy_search.envs.registry import check_env_spaces
from bayes_policy_search.evaluation import EVAL_SEED_OFFSET, EvalResult, evaluate, run_episode
from bayes_policy_search.logger import Logger
from bayes_policy_search.tasks import Task, get_task
from bayes_policy_search.validation import as_device, as_int

__all__ = ["PILCOBaseAgent"]


def _generator(seq: np.random.SeedSequence) -> torch.Generator:
    return torch.Generator().manual_seed(int(seq.generate_state(1, np.uint64)[0] >> 1))


class PILCOBaseAgent:
    """What PILCO and deep PILCO share: task and cost resolution, the separate evaluation env,
    the RBF controller, data, the learn loop, the SB3 surface and persistence.

    Subclasses set ``config_class`` and ``default_configs`` and implement :meth:`_new_model`,
    :meth:`_fit_model`, :meth:`_optimise_policy`, :meth:`_model_state` and
    :meth:`_load_model_state`.
    """

    config_class: ClassVar[type]
    default_configs: ClassVar[dict[str, Any]]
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
        if not hasattr(type(self), "config_class"):
            raise TypeError(
                f"{name} is the shared base of the PILCO baselines and cannot run on its own; "
                "use agents.PILCOAgent or agents.DeepPILCOAgent"
            )
        self.made_from = persistence.made_from(env, {}, None)  # asked for again on load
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
                f"gymnasium id or spec, or a wrapper gymnasium cannot recreate); register the "
                f"env and pass its id, or give it a spec and wrappers that record their arguments"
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
                row["eval/mean_return"] = self.evaluate(c.eval_episodes).mean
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

    def evaluate(self, episodes: int | None = None) -> EvalResult:
        """The evaluation after every real episode, on demand: ``episodes`` (default
        ``config.eval_episodes``) episodes on the fixed evaluation seeds and ``eval_env``,
        deterministic actions, as long as a real episode (``config.max_episode_steps``)."""
        c = self.config
        n = c.eval_episodes if episodes is None else as_int("episodes", episodes, 1)
        if n < 1:
            raise ValueError("evaluate: config.eval_episodes is 0; pass episodes >= 1")
        return evaluate(self, self.eval_env, episodes=n, max_steps=c.max_episode_steps)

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
            "made_from": self.made_from,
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
        persistence.check_made_from(path, state, env, kwargs)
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
