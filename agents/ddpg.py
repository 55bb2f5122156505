"""DDPGAgent: a thin adapter over ``stable_baselines3.DDPG`` with our agent surface.

The baseline of thesis 4.1.3 (Fig. 4.9). Hyperparameters per env are those of
rl-baselines3-zoo (``hyperparams/ddpg.yml``); anything not listed there is SB3's default.
Training episodes are recorded with the same fields as :class:`BayesPolicySearchAgent`'s
history (``episode``, ``return``, ``steps``, ``env_steps`` and, at evaluation points,
``eval/mean_return`` from :func:`bayes_policy_search.evaluation.evaluate`).
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import gymnasium
import numpy as np
from stable_baselines3 import DDPG
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import Logger as SB3Logger
from stable_baselines3.common.noise import NormalActionNoise, OrnsteinUhlenbeckActionNoise

from agents import persistence
from bayes_policy_search.envs import check_env_spaces
from bayes_policy_search.envs.wrappers import FiniteCheckWrapper
from bayes_policy_search.evaluation import EvalResult, evaluate
from bayes_policy_search.logger import Logger
from bayes_policy_search.tasks import Task, resolve_task
from bayes_policy_search.validation import as_device, as_int, check_fields


@dataclass(frozen=True)
class DDPGConfig:
    """rl-baselines3-zoo DDPG settings."""

    n_timesteps: int = 20_000
    """the zoo's training budget in env steps"""
    noise_type: str = "normal"
    """normal or ornstein-uhlenbeck exploration noise"""
    noise_std: float = 0.1
    gamma: float = 0.99
    learning_rate: float = 1e-3
    buffer_size: int = 1_000_000
    learning_starts: int = 100
    batch_size: int = 256
    train_freq: int = 1
    gradient_steps: int = 1
    net_arch: tuple[int, ...] = (400, 300)
    eval_every: int = 5
    """evaluate (10 fixed-seed episodes) after every this many training episodes"""
    eval_episodes: int = 10
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        check_fields(self)  # types: ints are ints, floats finite
        if self.noise_type not in ("normal", "ornstein-uhlenbeck"):
            raise ValueError(
                f"noise_type must be normal or ornstein-uhlenbeck, received {self.noise_type!r}"
            )
        for name in ("n_timesteps", "eval_every", "batch_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, received {getattr(self, name)}")


ZOO_CONFIGS: dict[str, DDPGConfig] = {
    "Pendulum-v1": DDPGConfig(
        n_timesteps=20_000,
        noise_type="normal",
        noise_std=0.1,
        gamma=0.98,
        buffer_size=200_000,
        learning_starts=10_000,
    ),
    "MountainCarContinuous-v0": DDPGConfig(
        n_timesteps=300_000, noise_type="ornstein-uhlenbeck", noise_std=0.5
    ),
}


class _EpisodeRecorder(BaseCallback):
    """Records every finished training episode; evaluates at fixed points; stops at a budget."""

    def __init__(self, agent: DDPGAgent, max_episodes: int | None) -> None:
        super().__init__()
        self.agent, self.max_episodes = agent, max_episodes
        self.ret, self.steps = 0.0, 0

    def _on_step(self) -> bool:
        a = self.agent
        self.ret += float(self.locals["rewards"][0])
        self.steps += 1
        if self.locals["dones"][0]:
            a.num_episodes += 1
            a.env_steps += self.steps
            info: dict[str, Any] = {
                "episode": a.num_episodes,
                "return": self.ret,
                "steps": self.steps,
                "env_steps": a.env_steps,
            }
            if a.num_episodes % a.config.eval_every == 0:
                info["eval/mean_return"] = a.evaluate().mean
            a.history.append(info)
            if a.logger is not None:
                scalars = {
                    "rollout/episode_return": self.ret,
                    "rollout/episode_steps": self.steps,
                    "rollout/env_steps": a.env_steps,
                    **{k: v for k, v in info.items() if "/" in k},
                }
                a.logger.episode(a.num_episodes, scalars, env_steps=a.env_steps)
            if a.callback is not None:
                a.callback("episode", info)
            self.ret, self.steps = 0.0, 0
            if self.max_episodes is not None and a.num_episodes >= self.max_episodes:
                return False
        return True


class DDPGAgent:
    """SB3 DDPG with the surface of :class:`agents.bps.BayesPolicySearchAgent`."""

    def __init__(
        self,
        env: str | Task | gymnasium.Env,
        config: DDPGConfig | None = None,
        *,
        seed: int = 0,
        device: str = "cpu",
        tensorboard_log: str | os.PathLike | None = None,
        callback: Any = None,
        eval_env: gymnasium.Env | None = None,
    ) -> None:
        self.task, self.env = resolve_task(env, {})
        self.made_from = persistence.made_from(env, {}, None)  # asked for again on load
        env_id = self.env_id = self.task.env_id
        if eval_env is None:
            if not self.task.can_make_env:
                raise ValueError(
                    f"DDPG needs an evaluation env apart from its training env, and {env_id!r} "
                    f"cannot be rebuilt: pass eval_env= (a separate instance of the env)"
                )
            eval_env = self.task.make_env()
        elif eval_env is self.env or getattr(eval_env, "unwrapped", None) is self.env.unwrapped:
            raise ValueError("eval_env must be a separate env instance, not the training env")
        self.eval_env = self.task.wrap(eval_env)
        check_env_spaces(self.env)
        device = str(as_device(device))
        self.config = config or ZOO_CONFIGS.get(env_id, DDPGConfig())
        self.seed, self.callback = int(seed), callback
        c = self.config
        A = self.env.action_space.shape[0]
        if c.noise_type == "normal":
            noise = NormalActionNoise(np.zeros(A), c.noise_std * np.ones(A))
        else:
            noise = OrnsteinUhlenbeckActionNoise(np.zeros(A), c.noise_std * np.ones(A))
        self._train_env = FiniteCheckWrapper(self.env)  # NaN from the env: a clear error
        self.model = DDPG(
            "MlpPolicy",
            self._train_env,
            learning_rate=c.learning_rate,
            buffer_size=c.buffer_size,
            learning_starts=c.learning_starts,
            batch_size=c.batch_size,
            gamma=c.gamma,
            train_freq=c.train_freq,
            gradient_steps=c.gradient_steps,
            action_noise=noise,
            policy_kwargs={"net_arch": list(c.net_arch)},
            seed=self.seed,
            device=device,
            verbose=0,
            **c.extra,
        )
        self.num_episodes, self.env_steps = 0, 0
        self.history: list[dict[str, Any]] = []
        self.logger = Logger(tensorboard_log) if tensorboard_log is not None else None
        if self.logger is not None:
            self.logger.layout("ddpg")
            self.logger.text("hyperparameters", json.dumps(asdict(self.config), indent=2))

    def learn(self, episodes: int | None = None, total_timesteps: int | None = None) -> DDPGAgent:
        """Train until ``episodes`` training episodes in total (or ``total_timesteps`` more env
        steps; default: the zoo budget)."""
        if episodes is not None:
            episodes = as_int("episodes", episodes, low=1)
        budget = total_timesteps or self.config.n_timesteps
        if budget < 1:
            raise ValueError(f"total_timesteps must be >= 1, received {budget}")
        if episodes is not None:
            budget = max(budget, 10_000_000)  # the episode count stops it
            if self.num_episodes >= episodes:
                return self
        # SB3's own logger, left unset, makes an empty tempdir/SB3-<time> folder per learn()
        # even at verbose=0; ours (tensorboard_log) records the episodes instead. SB3's own
        # TensorBoard log, where the config's extra asks for one, is left as asked
        if self.model.tensorboard_log is None:
            self.model.set_logger(SB3Logger(folder=None, output_formats=[]))
        self.model.learn(
            budget, callback=_EpisodeRecorder(self, episodes), reset_num_timesteps=False
        )
        if self.logger is not None:
            self.logger.flush()
        return self

    def evaluate(self, episodes: int | None = None) -> EvalResult:
        """The evaluation of training, on demand: ``episodes`` (default
        ``config.eval_episodes``) episodes on the fixed evaluation seeds and ``eval_env``,
        deterministic actions."""
        n = self.config.eval_episodes if episodes is None else as_int("episodes", episodes, 1)
        if n < 1:
            raise ValueError("evaluate: config.eval_episodes is 0; pass episodes >= 1")
        return evaluate(self, self.eval_env, episodes=n)

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        return self.model.predict(observation, state, episode_start, deterministic)

    def save(self, path: str | os.PathLike) -> None:
        """SB3's zip written to exactly ``path`` plus ``path.meta.json`` (env id, seed,
        counters)."""
        path = Path(path)
        with open(path, "wb") as f:  # a file object: SB3 adds no ".zip" to the name
            self.model.save(f)
        meta = {
            "env_id": self.env_id,
            "seed": self.seed,
            "num_episodes": self.num_episodes,
            "env_steps": self.env_steps,
            "made_from": self.made_from,
        }
        Path(os.fspath(path) + ".meta.json").write_text(json.dumps(meta))

    @classmethod
    def load(
        cls, path: str | os.PathLike, env: str | gymnasium.Env | None = None, **kwargs: Any
    ) -> DDPGAgent:
        """Rebuild a saved agent. SB3's format uses pickle: load only files you trust."""
        path = Path(path)
        meta_path = Path(os.fspath(path) + ".meta.json")
        if not path.is_file() or not meta_path.is_file():
            raise FileNotFoundError(f"no DDPG checkpoint at {path} (and {meta_path.name})")
        if "seed" in kwargs:  # not silently one or the other: the saved run's seed is its own
            raise ValueError(f"{path} keeps the seed it was trained with; do not pass seed=")
        meta = _read_meta(meta_path)
        persistence.check_made_from(path, meta, env, kwargs)
        agent = cls(env if env is not None else meta["env_id"], seed=meta["seed"], **kwargs)
        with open(path, "rb") as f:
            try:
                agent.model = DDPG.load(f, env=agent._train_env, device=agent.model.device)
            except (ValueError, KeyError, EOFError) as e:  # SB3's "wasn't a zip-file", ...
                raise ValueError(f"{path} is not a readable SB3 DDPG checkpoint ({e})") from e
        agent.num_episodes, agent.env_steps = meta["num_episodes"], meta["env_steps"]
        return agent


_META_FIELDS = {"env_id": str, "seed": int, "num_episodes": int, "env_steps": int}


def _read_meta(meta_path: Path) -> dict[str, Any]:
    """The ``.meta.json`` beside a DDPG checkpoint; ValueError naming the file if it is not
    the JSON object :meth:`DDPGAgent.save` writes."""
    try:
        meta = json.loads(meta_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"{meta_path} is corrupt (not JSON: {e}); save the agent again") from e
    if not isinstance(meta, dict):
        raise ValueError(f"{meta_path} is corrupt (not a JSON object); save the agent again")
    for key, kind in _META_FIELDS.items():
        if key not in meta or not isinstance(meta[key], kind) or isinstance(meta[key], bool):
            raise ValueError(
                f"{meta_path} is corrupt (no {kind.__name__} {key!r}); save the agent again"
            )
    return meta
