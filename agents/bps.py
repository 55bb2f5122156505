"""BayesPolicySearchAgent: thesis Algorithm 2 (Bayesian policy search) with an SB3-like surface.

    1  gather initial data D with random actions                   (random_episodes)
    2  sample the initial state distribution S_0                   (start_state_fn, every gen.)
    3  for each epoch:
    4      fit the approximate-GP models G on D                      (BLRRegressor.fit)
    5      optimise eq. 3.3 with CMA-ES over S_0, G, pi_theta         (RolloutEngine + CMA-ES)
    6-12   run one real episode with pi_theta(s, x), updating the belief x after each step
    13     add the episode to D

The thesis samples S_0 once (line 2); we draw fresh start states (and noise) every generation,
common to all candidates of that generation, so the policy cannot overfit 30 fixed starts.
Line 5, beyond the thesis (each switchable in BPSConfig): ``restarts`` extra searches from
fresh weights, the best judged on fresh imagined rollouts (``select_restart``), then the
check against the previous policy (``keep_incumbent``, ``incumbent_check``).
"""

from __future__ import annotations

import functools
import inspect
import math
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium
import numpy as np
import torch
from torch import Tensor

from bayes_policy_search.belief import BeliefEmbedding, DenseBelief
from bayes_policy_search.config import BPSConfig, RewardPrior, thesis_config
from bayes_policy_search.envs import (
    ShapedRewardWrapper,
    check_env_spaces,
    get_env_spec,
    make_env,
)
from bayes_policy_search.evaluation import Episode, evaluate, run_episode
from bayes_policy_search.logger import Logger
from bayes_policy_search.models.regressor import BLRRegressor
from bayes_policy_search.optim.cmaes import CMAESTrainer
from bayes_policy_search.policy import MLPPolicy, PopulationPolicy, check_policy
from bayes_policy_search.rollout import RolloutEngine

Callback = Callable[[str, dict[str, Any]], None]
CHECKPOINT_FORMAT = "bayes-policy-search/agent/1"
CHECKPOINT_NAME = "checkpoint.pt"
PREVIOUS_CHECKPOINT_NAME = "checkpoint.prev.pt"


class BayesPolicySearchAgent:
    """Model-based Bayesian policy search (thesis Algorithm 2).

    Args:
        env: a gymnasium id or an env with 1-D Box observations and bounded Box actions.
        config: settings; None takes the thesis settings for the env id.
        seed: seeds everything the agent draws (features, policy init, CMA-ES, rollouts, env).
        device: where rollouts run ("cpu", "cuda").
        tensorboard_log: a directory for TensorBoard events (None: no logging).
        policy: a user policy with the :class:`PopulationPolicy` interface (None: the thesis MLP).
        reward_fn: a torch reward ``(s, a, s') -> r`` for ``config.reward == "known"`` (None:
            the env's own, where the library knows it).
        start_state_fn: ``(P, generator) -> (P, S)`` samples of the reset distribution (None:
            the env's own where known, else resampled observed initial states).
        callback: ``callback(event, info)`` for progress ("episode", "generation", "fit").
    """

    def __init__(
        self,
        env: str | gymnasium.Env,
        config: BPSConfig | None = None,
        *,
        seed: int = 0,
        device: str | torch.device = "cpu",
        tensorboard_log: str | os.PathLike | None = None,
        policy: PopulationPolicy | None = None,
        reward_fn: Callable[[Tensor, Tensor, Tensor], Tensor] | None = None,
        start_state_fn: Callable[[int, torch.Generator], Tensor] | None = None,
        callback: Callback | None = None,
    ) -> None:
        self._env_factory: Callable[[], gymnasium.Env] | None = None
        if isinstance(env, str):
            env_id = env
            spec = get_env_spec(env_id)
            self._env_factory = functools.partial(_make_agent_env, env_id)
            env = self._env_factory()
        else:
            env_id = env.spec.id if env.spec is not None else type(env.unwrapped).__name__
            spec = get_env_spec(env_id) if env.spec is not None else None
        S, A = check_env_spaces(env)
        if config is None:
            config = thesis_config(env_id)
        if not isinstance(config, BPSConfig):
            raise ValueError(f"config must be a BPSConfig, received {type(config).__name__}")
        self.env, self.env_id, self.config = env, env_id, config
        self.seed, self.device = int(seed), torch.device(device)
        self.state_dim, self.action_dim = S, A
        self.callback = callback
        self.reward_fn = reward_fn or (spec.reward_fn if spec is not None else None)
        self.start_state_fn = start_state_fn or (spec.start_state_fn if spec is not None else None)
        self.terminal_fn = spec.terminal_fn if spec is not None else None
        if config.reward == "known" and self.reward_fn is None:
            raise ValueError(
                f"config.reward='known' but no reward function is known for {env_id!r}: pass "
                f"reward_fn=(s, a, s_next) -> r, or use reward='learned'"
            )
        self.rollout_dtype = torch.float64 if config.rollout_dtype == "float64" else torch.float32

        gen = torch.Generator().manual_seed(self.seed)
        self.dynamics = BLRRegressor(
            S + A,
            S,
            config.features,
            shared_covariance=config.shared_covariance,
            delta=config.delta_targets,
            kernel=config.kernel,
            noise_std_floor=config.noise_std_floor,
            max_lengthscale=config.max_lengthscale,
            max_snr=config.max_snr,
            seed=self.seed,
        )
        self.reward_model: BLRRegressor | None = None
        # the hand-set reward prior, until an observed reward rejects it (reward_prior_check)
        self._reward_prior_rejected = False
        if config.reward == "learned":
            self.reward_model = self._make_reward_model(config.reward_prior)
        self.belief_dim = (config.belief_dim or S) if config.belief_input else 0
        low = torch.as_tensor(env.action_space.low, dtype=torch.float64)
        high = torch.as_tensor(env.action_space.high, dtype=torch.float64)
        if policy is None:
            policy = MLPPolicy(
                S, A, low, high, belief_dim=self.belief_dim, hidden=config.hidden, generator=gen
            )
        check_policy(policy, S, A, self.belief_dim)
        self.policy = policy
        self.embedding = None
        if self.belief_dim:
            self.embedding = BeliefEmbedding(self._models(), self.belief_dim, gen)
        self.cmaes = CMAESTrainer(config.cmaes, self.seed)
        self.rollout_generator = torch.Generator().manual_seed(self.seed + 2)
        self.action_rng = np.random.RandomState(self.seed + 3)
        obs_space = env.observation_space
        lo, hi = np.asarray(obs_space.low, np.float64), np.asarray(obs_space.high, np.float64)
        self.state_low = torch.as_tensor(np.where(np.isfinite(lo), lo, -np.inf))
        self.state_high = torch.as_tensor(np.where(np.isfinite(hi), hi, np.inf))

        self.data: dict[str, list[np.ndarray]] = {"obs": [], "act": [], "rew": [], "next": []}
        self.initial_obs: list[np.ndarray] = []
        self.num_episodes = 0
        self.history: list[dict[str, Any]] = []
        self.tensorboard_log = tensorboard_log
        self.logger = Logger(tensorboard_log) if tensorboard_log is not None else None
        if self.logger is not None:
            self.logger.text("hyperparameters", config.to_json())
        self._live: list[DenseBelief] | None = None
        self._fitted = False
        self._eval_envs: list[gymnasium.Env] = []

    # ------------------------------------------------------------------ public surface
    def learn(
        self, episodes: int | None = None, *, checkpoint_dir: str | os.PathLike | None = None
    ) -> BayesPolicySearchAgent:
        """Run real episodes until ``episodes`` (default ``config.episodes``) have been run in
        total, the random ones included. Returns self.

        With ``checkpoint_dir``, the whole agent is saved there after every episode
        (``checkpoint.pt``, the one before kept as ``checkpoint.prev.pt``), so that
        :meth:`resume` continues exactly where the last finished episode left off.
        """
        total = self.config.episodes if episodes is None else int(episodes)
        if total < 1:
            raise ValueError(f"episodes must be >= 1, received {episodes}")
        while self.num_episodes < total:
            if self.num_episodes < self.config.random_episodes:
                self._random_episode()
            else:
                self._epoch()
            if checkpoint_dir is not None:
                self.checkpoint(checkpoint_dir)
        if self.logger is not None:
            self.logger.flush()
        return self

    def checkpoint(self, directory: str | os.PathLike) -> Path:
        """Save to ``directory/checkpoint.pt``, keeping the previous one as a fallback."""
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        current, previous = directory / CHECKPOINT_NAME, directory / PREVIOUS_CHECKPOINT_NAME
        if self.logger is not None:
            self.logger.flush()  # events up to this episode are on disk before the checkpoint
        if current.exists():
            os.replace(current, previous)
        self.save(current)
        return current

    @classmethod
    def resume(cls, directory: str | os.PathLike, **kwargs: Any) -> BayesPolicySearchAgent:
        """Load the newest readable checkpoint in ``directory`` (falling back to the previous
        one when the newest is truncated or corrupt)."""
        directory = Path(directory)
        errors = []
        for name in (CHECKPOINT_NAME, PREVIOUS_CHECKPOINT_NAME):
            path = directory / name
            if not path.is_file():
                continue
            try:
                return cls.load(path, **kwargs)
            except ValueError as exc:
                errors.append(f"{name}: {exc}")
        detail = "; ".join(errors) if errors else "no checkpoint files"
        raise ValueError(f"cannot resume from {directory}: {detail}")

    def predict(
        self,
        observation: np.ndarray,
        state: Any = None,
        episode_start: Any = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, None]:
        """Action for ``observation (S,)`` or ``(n, S)``: ``(action, None)`` like SB3.

        The policy sees the live belief (updated by :meth:`observe` since
        :meth:`reset_belief`); without one, the belief of the fitted models (embedding 0).
        """
        obs = np.asarray(observation, dtype=np.float64)
        single = obs.ndim == 1
        obs2 = obs.reshape(-1, obs.shape[-1]) if obs.ndim >= 1 else obs.reshape(1, -1)
        if obs2.shape[-1] != self.state_dim:
            raise ValueError(
                f"observation must be (S={self.state_dim},) or (n, S), received {obs.shape}"
            )
        if not np.all(np.isfinite(obs2)):
            raise ValueError("observation contains NaN or inf")
        s = torch.as_tensor(obs2, dtype=torch.float64)
        with torch.no_grad():
            e = None
            if self.embedding is not None:
                if self._live is not None and self._fitted and s.shape[0] == self._live[0].batch:
                    e = self.embedding(self._live).to(torch.float64)
                else:
                    e = torch.zeros(s.shape[0], self.belief_dim, dtype=torch.float64)
            a = self.policy(s, e)
        a = a.numpy().astype(self.env.action_space.dtype)
        return (a[0] if single else a), None

    # the evaluation harness may run episodes in lockstep with batched beliefs
    batched_episodes = True

    def reset_belief(self, num: int | None = None) -> None:
        """Start a real episode's belief at the fitted posterior; ``num`` beliefs for that many
        episodes in lockstep (then :meth:`observe` and :meth:`predict` take ``(num, ...)``)."""
        if not self._fitted:
            self._live = None
            return
        self._live = [DenseBelief(m, batch=num) for m in self._models()]

    def observe(self, s: np.ndarray, a: np.ndarray, r: Any, s_next: np.ndarray) -> None:
        """BayesUpdate of the live belief with a real transition (Algorithm 2, lines 8-11):
        ``s (S,)``, ``a (A,)``, a float ``r``, ``s_next (S,)``, or one row per lockstep episode."""
        if self._live is None:
            return
        s_t = torch.as_tensor(np.asarray(s, np.float64)).reshape(-1, self.state_dim)
        a_t = torch.as_tensor(np.asarray(a, np.float64)).reshape(-1, self.action_dim)
        s2 = torch.as_tensor(np.asarray(s_next, np.float64)).reshape(-1, self.state_dim)
        r_t = torch.as_tensor(np.asarray(r, np.float64)).reshape(-1, 1)
        if not s_t.shape[0] == a_t.shape[0] == s2.shape[0] == r_t.shape[0] == self._live[0].batch:
            raise ValueError(
                f"observe expects {self._live[0].batch} transition(s) (the live belief's "
                f"batch), received s {tuple(s_t.shape)}, a {tuple(a_t.shape)}, "
                f"r {tuple(r_t.shape)}, s_next {tuple(s2.shape)}"
            )
        x = torch.cat([s_t, a_t], -1)
        targets = [(x, self.dynamics.targets(x, s2))]
        if self.reward_model is not None:
            xr = x if self.config.reward_inputs == "sa" else torch.cat([x, s2], -1)
            targets.append((xr, self.reward_model.targets(xr, r_t)))
        with torch.no_grad():
            for belief, (xi, t) in zip(self._live, targets):
                if belief.batched:
                    belief.observe_raw(xi, t)
                else:
                    belief.observe_raw(xi[0], t[0])

    # ------------------------------------------------------------------ Algorithm 2
    def _models(self) -> list[BLRRegressor]:
        return [self.dynamics] + ([self.reward_model] if self.reward_model is not None else [])

    def _episode_seed(self) -> int:
        return self.seed * 100_003 + self.num_episodes

    def _random_episode(self) -> None:
        t0 = time.perf_counter()
        ep = run_episode(
            self.env,
            self,
            seed=self._episode_seed(),
            max_steps=self.config.max_episode_steps,
            random_actions=self.action_rng,
        )
        self._add_episode(ep)
        self._log_episode(ep, {"time/episode_s": time.perf_counter() - t0, "random": True})

    def _dataset(self) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        cat = {k: torch.as_tensor(np.concatenate(v, 0)) for k, v in self.data.items()}
        return cat["obs"], cat["act"], cat["rew"], cat["next"]

    def _make_reward_model(self, prior: RewardPrior | None) -> BLRRegressor:
        """The learned reward regressor: hand-set hyperparameters (``prior``) or LML-fitted."""
        c = self.config
        S, A = self.dynamics.out_dim, self.dynamics.in_dim - self.dynamics.out_dim
        r_in = S + A + (S if c.reward_inputs == "sas" else 0)
        # hand-set hyperparameters are in raw reward units: no target standardisation, and
        # the regressor's own noise floor (the config's is for standardised units)
        if prior is None:
            extra = {
                "noise_std_floor": c.noise_std_floor,
                "max_lengthscale": c.max_lengthscale,
                "max_snr": c.max_snr,
            }
        else:
            extra = {
                "lengthscale": prior.lengthscale,
                "signal_std": prior.signal_std,
                "noise_std": prior.noise_std,
                "prior_std": prior.prior_std,
                "normalize_targets": False,
            }
        return BLRRegressor(
            r_in, 1, c.reward_features, kernel=c.kernel, seed=self.seed + 1, **extra
        )

    def _check_reward_prior(self, xr: Tensor, rew: Tensor) -> float:
        """Largest standardised residual ``|r - m(x)| / sd(x)`` (predictive sd, noise
        included) of the observed rewards under the hand-set reward model just fitted.

        Beyond ``config.reward_prior_check`` the data reject the hand-set prior, and from then
        on the reward hyperparameters are fitted by LML. On MountainCar the hand-set prior
        (length-scale 1 on standardised inputs) cannot represent the goal's step: fitted on
        seed 2's first success it predicts +14 at the +100 goal transitions, -13 on average
        over the five steps before them, and swings to +-62 at x < 0; the LML fit on the same
        data predicts +87 at the goal and stays within +-4 at x < 0
        (results/oneoff/mountaincar_reward_fit.py, output beside it).
        Not in the thesis, whose seed code keeps the hand-set values.
        """
        mean, var = self.reward_model.predict(xr)
        return float(((rew - mean[:, 0]).abs() / var[:, 0].sqrt()).max())

    def fit_models(self) -> dict[str, float]:
        """Algorithm 2 line 4: fit dynamics (and reward) models on all data."""
        obs, act, rew, nxt = self._dataset()
        x = torch.cat([obs, act], -1)
        out = {
            "model/dynamics_nll": self.dynamics.fit(
                x, nxt, iterations=self.config.fit_iterations
            ).nll_per_point
        }
        if self.reward_model is not None:
            xr = x if self.config.reward_inputs == "sa" else torch.cat([x, nxt], -1)
            c = self.config
            hand_set = c.reward_prior is not None and not self._reward_prior_rejected
            out["model/reward_nll"] = self.reward_model.fit(
                xr, rew.unsqueeze(-1), fit_hyperparameters=not hand_set,
                iterations=c.fit_iterations,
            ).nll_per_point  # fmt: skip
            if hand_set and c.reward_prior_check is not None:
                z = self._check_reward_prior(xr, rew)
                out["model/reward_prior_max_residual"] = z
                if z > c.reward_prior_check:
                    self._reward_prior_rejected = True
                    self.reward_model = self._make_reward_model(None)
                    out["model/reward_nll"] = self.reward_model.fit(
                        xr, rew.unsqueeze(-1), iterations=c.fit_iterations
                    ).nll_per_point
            if c.reward_prior is not None:
                out["model/reward_prior_rejected"] = float(self._reward_prior_rejected)
        self.policy_input_normalization(obs)
        self._fitted = True
        return out

    def policy_input_normalization(self, obs: Tensor) -> None:
        """Normalise the policy's state input with the statistics of all observed states.

        Once a policy episode has run, the policy keeps its input-output map through the new
        statistics (``keep_function``, where the policy's ``set_input_normalization`` takes
        it): otherwise each refit would silently change the policy that CMA-ES warm-starts from
        and the incumbent check defends (Pendulum seed 0: after its first, solved, policy episode
        the cos-theta mean moves by 0.77 old standard deviations and the sin-theta and
        thetadot stds shrink to 0.71x; results/oneoff/pendulum_state_stats.py). Before that,
        the initial random weights are meant for standardised inputs and the statistics are
        simply set.
        """
        fn = getattr(self.policy, "set_input_normalization", None)
        if fn is None:
            return
        ran = self.num_episodes > self.config.random_episodes
        if ran and "keep_function" in inspect.signature(fn).parameters:
            fn(obs.mean(0), obs.std(0), keep_function=True)
        else:
            fn(obs.mean(0), obs.std(0))

    def rollout_engine(self, horizon: int | None = None) -> RolloutEngine:
        """The batched rollout engine on the current models (``horizon`` None: config's H)."""
        c = self.config
        return RolloutEngine(
            self.dynamics,
            self.policy,
            horizon=c.horizon if horizon is None else horizon,
            gamma=c.gamma,
            reward_model=self.reward_model,
            reward_fn=self.reward_fn if self.reward_model is None else None,
            reward_inputs=c.reward_inputs,
            sample_reward=c.sample_reward,
            track_belief=c.belief_tracking,
            embedding=self.embedding,
            state_low=self.state_low,
            state_high=self.state_high,
            terminal_fn=self.terminal_fn if c.imagined_termination else None,
            dtype=self.rollout_dtype,
            device=self.device,
        )

    def sample_start_states(self, num: int) -> Tensor:
        """``(num, S)`` start states of imagined rollouts: draws of the initial state
        distribution (Algorithm 2, line 2), of which a fraction ``config.visited_starts`` are
        replaced by states visited in the real episodes the policy has run so far (uniformly
        over their steps; the random episodes do not count, so the first epoch is Algorithm 2's)."""
        policy_obs = self.data["obs"][self.config.random_episodes :]
        n_visited = round(num * self.config.visited_starts) if policy_obs else 0
        n_init = num - n_visited
        parts = []
        if n_init > 0:
            if self.start_state_fn is not None:
                parts.append(self.start_state_fn(n_init, self.rollout_generator).to(torch.float64))
            else:
                init = torch.as_tensor(np.stack(self.initial_obs))
                idx = torch.randint(len(init), (n_init,), generator=self.rollout_generator)
                parts.append(init[idx].to(torch.float64))
        if n_visited > 0:
            visited = torch.as_tensor(np.concatenate(policy_obs, 0))
            idx = torch.randint(len(visited), (n_visited,), generator=self.rollout_generator)
            parts.append(visited[idx].to(torch.float64))
        return torch.cat(parts, 0)

    def _epoch(self) -> None:
        c = self.config
        t0 = time.perf_counter()
        scalars = self.fit_models()
        scalars["time/fit_s"] = time.perf_counter() - t0

        engine = self.rollout_engine()
        reruns = [0]

        def fitness(thetas: Tensor) -> Tensor:
            s0 = self.sample_start_states(c.particles)
            noise = engine.draw_noise(c.particles, self.rollout_generator)
            res = engine.evaluate(thetas.to(self.device), s0, noise)
            reruns[0] += res.float64_rerun
            return res.returns.to(torch.float64)

        def on_generation(entry: dict[str, Any]) -> None:
            if self.callback is not None:
                self.callback("generation", {"episode": self.num_episodes, **entry})

        t1 = time.perf_counter()
        x0 = self.policy.get_flat().detach().cpu().numpy()
        result = self.cmaes.optimize(fitness, x0, callback=on_generation)
        theta = torch.as_tensor(result.theta, dtype=torch.float64)
        restarts = []
        for _ in range(c.restarts):
            x_fresh = self.cmaes.random_start(x0.shape[0])
            r = self.cmaes.optimize(fitness, x_fresh, callback=on_generation)
            restarts.append(torch.as_tensor(r.theta, dtype=torch.float64))
            if r.best_fitness > result.best_fitness:
                result = r  # the logged cmaes/* fitness scalars follow the best search
        if restarts:
            theta, check = self.select_restart(theta, restarts, engine)
            scalars.update(check)
        # the incumbent is the policy of the last policy episode: before the first one the
        # policy is its random initialisation, which no evidence chose, so there is no check
        # (on MountainCar, where imagined returns are mostly reward-model noise, a check
        # against it kept the do-nothing start twice over candidates that scored 93 for real)
        if c.keep_incumbent and self.num_episodes > c.random_episodes:
            theta, check = self.incumbent_check(torch.as_tensor(x0), theta, engine)
            scalars.update(check)
        self.policy.set_flat(theta)
        scalars["time/optimise_s"] = time.perf_counter() - t1
        last = result.history[-1]
        scalars.update(
            {
                "cmaes/best_fitness": result.best_fitness,
                "cmaes/mean_fitness": last["mean"],
                "cmaes/sigma": last["sigma"],
                "cmaes/nonfinite": float(sum(h["n_nonfinite"] for h in result.history)),
                "cmaes/float64_reruns": float(reruns[0]),
            }
        )

        # the real episode (Algorithm 2 lines 6-12), with the live belief
        t2 = time.perf_counter()
        ep = run_episode(self.env, self, seed=self._episode_seed(), max_steps=c.max_episode_steps)
        scalars["time/episode_s"] = time.perf_counter() - t2
        scalars.update(self._model_error(ep))
        scalars.update(self._imagined_vs_real(engine, ep))
        self._add_episode(ep)
        self._log_episode(ep, scalars)

    def incumbent_check(
        self, incumbent: Tensor, candidate: Tensor, engine: RolloutEngine | None = None
    ) -> tuple[Tensor, dict[str, float]]:
        """The better of two flat policies under the current models (``config.keep_incumbent``).

        Both are scored on the same fresh start states and noise, ``config.eval_particles``
        particles over ``config.incumbent_horizon`` steps; these draws are independent of the
        ones CMA-ES selected on, so neither score carries the optimiser's selection bias. Ties go
        to the candidate; with ``config.incumbent_margin`` > 0 the candidate must win by that many
        standard errors of the difference. Returns the chosen vector and the logged ``cmaes/*``
        scalars.
        """
        returns = self._judge([incumbent, candidate], engine)  # (2, P)
        inc_ret, cand_ret = returns.mean(-1).tolist()
        # standard error of the mean particle-wise difference (same starts and noise for both)
        diff = returns[1] - returns[0]
        se = float(diff.std() / math.sqrt(diff.numel())) if diff.numel() > 1 else 0.0
        keep = inc_ret > cand_ret - self.config.incumbent_margin * se
        keep = keep or not math.isfinite(cand_ret)
        scalars = {
            "cmaes/incumbent_return": inc_ret,
            "cmaes/candidate_return": cand_ret,
            "cmaes/incumbent_diff_se": se,
            "cmaes/kept_incumbent": float(keep),
        }
        return (incumbent if keep else candidate).to(torch.float64), scalars

    def select_restart(
        self, warm: Tensor, restarts: list[Tensor], engine: RolloutEngine | None = None
    ) -> tuple[Tensor, dict[str, float]]:
        """The best of the warm-started search's result and the restarts' (``config.restarts``)
        under the current models, judged like :meth:`incumbent_check` (fresh common random
        numbers, ``eval_particles`` particles, ``incumbent_horizon`` steps). Ties go to the
        warm-started one. Returns the chosen vector and the logged ``cmaes/*`` scalars."""
        rets = self._judge([warm, *restarts], engine).mean(-1).tolist()
        finite = [r if math.isfinite(r) else -math.inf for r in rets]
        i = max(range(len(finite)), key=lambda k: (finite[k], -k))
        scalars = {
            "cmaes/warm_search_return": rets[0],
            "cmaes/best_restart_return": max(finite[1:]),
            "cmaes/took_restart": float(i > 0),
        }
        return ([warm, *restarts][i]).to(torch.float64), scalars

    def _judge(self, thetas: list[Tensor], engine: RolloutEngine | None) -> Tensor:
        """Imagined returns ``(len(thetas), eval_particles)`` of flat policies, per particle, on
        one fresh draw of start states and noise (``incumbent_horizon`` steps)."""
        c = self.config
        horizon = c.incumbent_horizon or c.horizon
        if engine is None or engine.horizon != horizon:
            engine = self.rollout_engine(horizon)
        s0 = self.sample_start_states(c.eval_particles)
        noise = engine.draw_noise(c.eval_particles, self.rollout_generator)
        stacked = torch.stack([torch.as_tensor(t) for t in thetas]).to(self.device, torch.float64)
        return engine.evaluate(stacked, s0, noise).particle_returns.cpu()

    def _model_error(self, ep: Episode) -> dict[str, float]:
        """One-step error of the fitted models on the new episode, before it is added."""
        x = torch.as_tensor(np.concatenate([ep.observations, ep.actions], -1))
        nxt = torch.as_tensor(ep.next_observations)
        mean, _ = self.dynamics.predict(x)
        out = {
            "model/dynamics_one_step_rmse": float((mean - nxt).pow(2).mean().sqrt()),
            "model/dynamics_one_step_nll": self.dynamics.negative_log_likelihood(x, nxt),
        }
        if self.reward_model is not None:
            xr = x if self.config.reward_inputs == "sa" else torch.cat([x, nxt], -1)
            rm, _ = self.reward_model.predict(xr)
            r = torch.as_tensor(ep.rewards)
            out["model/reward_one_step_rmse"] = float((rm[:, 0] - r).pow(2).mean().sqrt())
        return out

    def _imagined_vs_real(self, engine: RolloutEngine, ep: Episode) -> dict[str, float]:
        """The chosen policy's imagined return from the real start state vs the real return
        over the same H steps (what separates them is model error or start-state mismatch)."""
        c = self.config
        s0 = torch.as_tensor(ep.observations[:1]).expand(c.eval_particles, -1)
        noise = engine.draw_noise(c.eval_particles, self.rollout_generator)
        theta = self.policy.get_flat().detach().unsqueeze(0)
        imagined = float(engine.evaluate(theta, s0, noise).returns[0])
        T = min(c.horizon, ep.steps)
        real = float(np.sum(ep.rewards[:T] * c.gamma ** np.arange(T)))
        return {"rollout/imagined_return_H": imagined, "rollout/real_return_H": real}

    def _add_episode(self, ep: Episode) -> None:
        self.data["obs"].append(ep.observations)
        self.data["act"].append(ep.actions)
        self.data["rew"].append(ep.rewards)
        self.data["next"].append(ep.next_observations)
        self.initial_obs.append(ep.observations[0])
        self.num_episodes += 1

    def _log_episode(self, ep: Episode, scalars: dict[str, Any]) -> None:
        info: dict[str, Any] = {
            "episode": self.num_episodes,
            "return": ep.total_return,
            "steps": ep.steps,
            **scalars,
        }
        if self.config.eval_episodes > 0:
            t0 = time.perf_counter()
            # built from the id, the agent can make one env per evaluation episode, and the
            # harness runs them in lockstep (same returns as one after another, ~10x faster)
            n = self.config.eval_episodes
            if self._env_factory is not None and len(self._eval_envs) < n:
                self._eval_envs += [self._env_factory() for _ in range(n - len(self._eval_envs))]
            res = evaluate(
                self,
                self.env,
                episodes=n,
                max_steps=self.config.max_episode_steps,
                envs=self._eval_envs or None,
            )
            info["eval/mean_return"] = res.mean
            info["eval/std_return"] = res.std
            info["time/eval_s"] = time.perf_counter() - t0
        self.history.append(info)
        if self.logger is not None:
            step = self.num_episodes
            self.logger.scalar("rollout/episode_return", ep.total_return, step)
            self.logger.scalar("rollout/episode_steps", ep.steps, step)
            env_steps = int(sum(len(r) for r in self.data["rew"]))
            self.logger.scalar("rollout/env_steps", env_steps, step)
            for k, v in info.items():
                if "/" in k and isinstance(v, (int, float)) and math.isfinite(v):
                    self.logger.scalar(k, v, step)
        if self.callback is not None:
            self.callback("episode", info)

    # ------------------------------------------------------------------ persistence
    def save(self, path: str | os.PathLike) -> None:
        """Write the agent (config, models, policy, data, RNG states) to ``path`` atomically."""
        path = Path(path)
        state = {
            "format": CHECKPOINT_FORMAT,
            "env_id": self.env_id,
            "seed": self.seed,
            "config": self.config.to_dict(),
            "num_episodes": self.num_episodes,
            "fitted": self._fitted,
            "reward_prior_rejected": self._reward_prior_rejected,
            "dynamics": self.dynamics.state_dict(),
            "reward_model": None if self.reward_model is None else self.reward_model.state_dict(),
            "policy": self.policy.state_dict(),
            "data": {k: [torch.as_tensor(a) for a in v] for k, v in self.data.items()},
            "initial_obs": [torch.as_tensor(a) for a in self.initial_obs],
            "cmaes": self.cmaes.state_dict(),
            "rollout_generator": self.rollout_generator.get_state(),
            "action_rng": _rng_state(self.action_rng),
            "history": self.history,
        }
        tmp = path.with_name(path.name + ".tmp")
        with open(tmp, "wb") as f:
            torch.save(state, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)

    @classmethod
    def load(
        cls, path: str | os.PathLike, env: str | gymnasium.Env | None = None, **kwargs: Any
    ) -> BayesPolicySearchAgent:
        """Rebuild an agent saved by :meth:`save` (``torch.load(weights_only=True)``: no code
        in the file can run). ``env`` defaults to a new env of the saved id."""
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"no checkpoint at {path}")
        try:
            state = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as exc:  # torch raises several types for corrupt/unsafe files
            raise ValueError(
                f"{path} is not a readable bayes-policy-search checkpoint (corrupt, truncated "
                f"or containing objects that cannot be loaded safely): {exc}"
            ) from None
        if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
            raise ValueError(f"{path} is not a bayes-policy-search agent checkpoint")
        config = BPSConfig.from_dict(state["config"])
        agent = cls(
            env if env is not None else state["env_id"], config, seed=state["seed"], **kwargs
        )
        agent.dynamics.load_state_dict(state["dynamics"])
        if agent.reward_model is not None:
            if state.get("reward_prior_rejected", False):
                agent._reward_prior_rejected = True
                agent.reward_model = agent._make_reward_model(None)
            agent.reward_model.load_state_dict(state["reward_model"])
        agent.policy.load_state_dict(state["policy"])
        agent.data = {k: [t.numpy() for t in v] for k, v in state["data"].items()}
        agent.initial_obs = [t.numpy() for t in state["initial_obs"]]
        agent.num_episodes = int(state["num_episodes"])
        agent._fitted = bool(state["fitted"])
        agent.cmaes.load_state_dict(state["cmaes"])
        agent.rollout_generator.set_state(state["rollout_generator"])
        agent.action_rng.set_state(_rng_from_state(state["action_rng"]))
        agent.history = list(state["history"])
        if agent.logger is not None:  # continue the curves: drop events past the checkpoint
            agent.logger.close()
            agent.logger = Logger(agent.tensorboard_log, purge_step=agent.num_episodes + 1)
        return agent


def _make_agent_env(env_id: str) -> gymnasium.Env:
    """The env an agent built from ``env_id`` runs on (shaped where the library shapes it)."""
    spec = get_env_spec(env_id)
    env = make_env(env_id)
    return ShapedRewardWrapper(env, spec.reward_fn) if spec.shaped else env


def _rng_state(rng: np.random.RandomState) -> dict[str, Any]:
    name, key, pos, has_gauss, gauss = rng.get_state()
    return {
        "name": name,
        "key": [int(k) for k in key],
        "pos": int(pos),
        "has_gauss": int(has_gauss),
        "gauss": float(gauss),
    }


def _rng_from_state(d: dict[str, Any]) -> tuple:
    return (d["name"], np.asarray(d["key"], dtype=np.uint32), d["pos"], d["has_gauss"], d["gauss"])
