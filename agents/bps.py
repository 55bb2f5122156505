"""BayesPolicySearchAgent: thesis Algorithm 2 with the stable-baselines3 surface.

    1  gather initial data D with random actions                   (random_episodes)
    2  sample the initial state distribution S_0                   (WorldModel.sample_start_states)
    3  for each epoch:
    4      fit the approximate-GP models G on D                      (WorldModel.fit)
    5      optimise eq. 3.3 with CMA-ES over S_0, G, pi_theta         (PolicySearch.run)
    6-12   run one real episode with pi_theta(s, x), updating the belief x after each step
                                                                     (predict's state)
    13     add the episode to D

The thesis samples S_0 once (line 2); we draw fresh start states (and noise) every generation,
common to all candidates of that generation, so the policy cannot overfit fixed starts.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium
import numpy as np
import torch

from agents import dashboard, persistence
from bayes_policy_search import model_checks
from bayes_policy_search.config import BPSConfig
from bayes_policy_search.envs import check_env_spaces, with_action_repeat
from bayes_policy_search.evaluation import Episode, EvalResult, evaluate, run_episode
from bayes_policy_search.logger import Logger
from bayes_policy_search.optim.cmaes import CMAESTrainer
from bayes_policy_search.parallel import RolloutWorkers, check_shareable
from bayes_policy_search.policy import MLPPolicy, PopulationPolicy
from bayes_policy_search.resources import check_memory
from bayes_policy_search.search import PolicySearch
from bayes_policy_search.seeding import Seeds
from bayes_policy_search.tasks import (
    Task,
    check_task_functions,
    episode_decisions,
    resolve_config,
    resolve_episode_horizon,
    resolve_task,
    time_limit_of,
)
from bayes_policy_search.user_policy import as_population_policy
from bayes_policy_search.validation import (
    as_device,
    as_int,
    as_observations,
    check_episode_limit,
)
from bayes_policy_search.world_model import BeliefState, WorldModel

Callback = Callable[[str, dict[str, Any]], None]


class BayesPolicySearchAgent:
    """Model-based Bayesian policy search (thesis Algorithm 2).

    Args:
        env: a gymnasium id, a :class:`Task`, or an env (1-D Box observations, bounded Box
            actions); an env object gets the same shaping its task gives an env made from
            the id.
        config: settings; None takes the task's thesis settings. A config for another env id
            is refused.
        seed: seeds every random stream of the agent (``bayes_policy_search.seeding``).
        device: where rollouts run ("cpu", "cuda").
        workers: CPU processes for the policy search (1: this one only; BENCHMARKS.md has
            the speed-up): an epoch's CMA-ES searches (``config.restarts`` > 0) run side by
            side, one per process, with the same results as in one process; a single search
            shares each generation's candidates, the same results up to the round-off of a
            split batch (``bayes_policy_search.parallel``); a rerun with the same workers is
            exact. The policy, reward_fn, terminal_fn and start_state_fn must then be
            picklable.
        tensorboard_log: a directory for TensorBoard events (None: no logging).
        tensorboard_figures: model pictures after every fit (about 0.5 s per episode);
            None: where matplotlib is installed.
        policy: an ``nn.Module`` with ``forward(s, e=None) -> a`` or a PopulationPolicy
            (None: the thesis MLP).
        reward_fn: ``(s, a, s') -> r`` in torch; the reward is then known (``reward="auto"``).
        terminal_fn: ``(s, a, s') -> bool``; imagined rollouts then end where it says.
        boundary_fn: ``(s, a, s') -> bool``, a wall the model cannot learn (Task.boundary_fn).
        start_state_fn: ``(P, generator) -> (P, S)`` draws of the reset distribution.
        callback: ``callback(event, info)`` for progress ("episode", "generation").
    """

    batched_episodes = True  # the harness may run evaluation episodes in lockstep

    def __init__(
        self,
        env: str | Task | gymnasium.Env,
        config: BPSConfig | None = None,
        *,
        seed: int = 0,
        device: str | torch.device = "cpu",
        workers: int = 1,
        tensorboard_log: str | os.PathLike | None = None,
        tensorboard_figures: bool | None = None,
        policy: Any = None,
        reward_fn: Callable | None = None,
        terminal_fn: Callable | None = None,
        boundary_fn: Callable | None = None,
        start_state_fn: Callable | None = None,
        callback: Callback | None = None,
    ) -> None:
        user = {
            "reward_fn": reward_fn,
            "terminal_fn": terminal_fn,
            "boundary_fn": boundary_fn,
            "start_state_fn": start_state_fn,
        }
        self.task, self.env = resolve_task(env, user)
        # what a checkpoint cannot hold, asked for again on load (persistence.made_from)
        self.made_from = persistence.made_from(env, user, policy)
        S, A = check_env_spaces(self.env)
        self.state_dim, self.action_dim = S, A
        check_task_functions(self.task, S, A)
        limit = time_limit_of(self.env)
        self.config = c = resolve_episode_horizon(resolve_config(config, self.task), limit)
        check_episode_limit(c, self.env)
        # decisions per real episode where known: continued particles stop there
        episode_steps = episode_decisions(c, limit)
        self.env = with_action_repeat(self.env, c.action_repeat)
        self.seeds, self.device = Seeds(seed), as_device(device)
        check_memory(c, S, A)
        self.seed, self.callback = self.seeds.seed, callback
        space = self.env.observation_space
        low = torch.as_tensor(np.asarray(space.low, np.float64))
        high = torch.as_tensor(np.asarray(space.high, np.float64))
        self.world = WorldModel(
            S, A, c, self.seeds, reward_fn=self.task.reward_fn, terminal_fn=self.task.terminal_fn,
            boundary_fn=self.task.boundary_fn, start_state_fn=self.task.start_state_fn,
            state_low=low, state_high=high,
        )  # fmt: skip
        K = self.world.belief_dim
        a_low = torch.as_tensor(self.env.action_space.low, dtype=torch.float64)
        a_high = torch.as_tensor(self.env.action_space.high, dtype=torch.float64)
        if policy is None:
            gen = self.seeds.torch("policy_init")
            policy = MLPPolicy(S, A, a_low, a_high, belief_dim=K, hidden=c.hidden, generator=gen)
        self.policy: PopulationPolicy = as_population_policy(policy, S, A, K, a_low, a_high)
        self.workers = as_int("workers", workers, low=1)
        if self.workers > 1:
            w = self.world
            check_shareable(
                self.device, self.policy, w.reward_fn, w.terminal_fn, w.boundary_fn,
                w.start_state_fn,
            )  # fmt: skip
        self._pool: RolloutWorkers | None = None
        self.cmaes = CMAESTrainer(c.cmaes, self.seeds.int("cmaes") % 2**32)
        self.rollout_generator = self.seeds.torch("rollouts")
        self.action_rng = self.seeds.numpy("random_actions")
        self.search = PolicySearch(
            c, self.cmaes, self.rollout_generator, self.world.sample_start_states, episode_steps
        )
        self.num_episodes, self.fit_count, self.generations = 0, 0, 0
        self.history: list[dict[str, Any]] = []
        self.tensorboard_log = tensorboard_log
        self.figures = dashboard.resolve_figures(tensorboard_figures, tensorboard_log is not None)
        self.logger = Logger(tensorboard_log) if tensorboard_log is not None else None
        if self.logger is not None:
            self.logger.layout("bps")
            self.logger.text("hyperparameters", c.to_json())
        self._eval_envs: list[gymnasium.Env] = []

    # ------------------------------------------------------------------ SB3 surface
    def learn(
        self, episodes: int | None = None, *, checkpoint_dir: str | os.PathLike | None = None
    ) -> BayesPolicySearchAgent:
        """Run real episodes until ``episodes`` (default ``config.episodes``) have run in
        total, the random ones included; with ``checkpoint_dir`` save after every episode."""
        total = self.config.episodes if episodes is None else as_int("episodes", episodes, low=1)
        if checkpoint_dir is not None and self.num_episodes == 0:
            self.checkpoint(checkpoint_dir)  # the first (random) episode is resumable too
        if (
            self.workers > 1
            and self._pool is None
            and total > max(self.num_episodes, self.config.random_episodes)
        ):
            # started now, the workers import torch and this package while the random
            # episodes run and the first fit runs, not while the first search waits for them
            self._pool = RolloutWorkers(self.workers)
        while self.num_episodes < total:
            if self.num_episodes < self.config.random_episodes:
                self._random_episode()
            else:
                self._epoch()
            if checkpoint_dir is not None:
                self.checkpoint(checkpoint_dir)
        if self.logger is not None:
            metrics = dashboard.final_metrics(self.history, self.task.solved_threshold)
            self.logger.hparams(self.config.to_dict(), metrics, step=self.num_episodes)
            self.logger.flush()
        return self

    def predict(
        self,
        observation: Any,
        state: BeliefState | None = None,
        episode_start: Any = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, BeliefState | None]:
        """``(action, state)`` for ``observation (S,)`` or ``(n, S)``, the SB3 way.

        ``state`` carries the belief of the episode(s) (None: a fresh one at the fitted
        posterior); each call first updates it with the transition from the previous call's
        observation and action to this observation, except where ``episode_start`` is True,
        where it starts afresh. The state is updated in place and returned. Before the first
        fit, or with belief input off, the state stays None. The policy is deterministic, so
        ``deterministic`` changes nothing (as for SB3's DDPG and TD3)."""
        s, single = as_observations(observation, self.state_dim)
        e, state = self.world.policy_belief_input(state, episode_start, s, self.fit_count)
        with torch.no_grad():
            a = self.policy(s, e).detach().to(torch.float64)
        if not torch.isfinite(a).all():
            raise ValueError("the policy returned a non-finite action; check the policy's forward")
        a_env = a.numpy().astype(self.env.action_space.dtype)
        if state is not None:
            state.prev = (s, torch.as_tensor(a_env, dtype=torch.float64))
        return (a_env[0] if single else a_env), state

    # ------------------------------------------------------------------ Algorithm 2
    def _random_episode(self) -> None:
        t0 = time.perf_counter()
        seed = self.seeds.episode_seed(self.num_episodes)
        ep = run_episode(
            self.env,
            self,
            seed=seed,
            max_steps=self.config.max_decisions,
            random_actions=self.action_rng,
            hold=self.config.random_action_hold,
        )
        self._add_episode(ep, {"time/episode_s": time.perf_counter() - t0})

    def _epoch(self) -> None:
        c = self.config
        t0 = time.perf_counter()
        scalars = self.world.fit()
        self.fit_count += 1
        self._normalise_policy_inputs()
        scalars["time/fit_s"] = time.perf_counter() - t0
        t1 = time.perf_counter()
        engine, judge = self.world.search_engines(self.policy, self.device)
        scalars["rollout/horizon"] = engine.horizon  # config.horizon_max: it grows
        # before the first policy episode the incumbent is the random initialisation, which
        # no evidence chose, so there is no check
        check = c.keep_incumbent and self.num_episodes > c.random_episodes
        incumbent = self.world.incumbent_engine(self.policy, self.device) if check else None
        if self.workers > 1:  # whole searches side by side, or a generation's candidates split
            self._pool = self._pool or RolloutWorkers(self.workers)
            shared = self._pool.share(engine)
            judge = shared if judge is engine else self._pool.share(judge, "judge")
            engine = shared
            if incumbent is not None:
                incumbent = self._pool.share(incumbent, "incumbent")
        x0 = self.policy.get_flat()
        last = None
        if check and c.incumbent_bias_correction:  # the incumbent ran the last real episode
            last = self.world.last_episode_return(c.incumbent_horizon or engine.horizon)
        theta, found = self.search.run(
            x0, engine, judge, check_incumbent=check, on_generation=self._on_generation,
            incumbent_engine=incumbent, last_episode=last,
            sample_starts=self.world.start_sampler(),
        )  # fmt: skip
        self.policy.set_flat(theta)
        kept = found.get("cmaes/kept_incumbent", 0.0) == 1.0
        self.world.choose_policy_models(kept)
        if kept and incumbent is not None:
            engine = incumbent  # the kept policy's imagined return (horizon_returns) too
        scalars.update(found)
        scalars["time/optimise_s"] = time.perf_counter() - t1
        t2 = time.perf_counter()
        seed = self.seeds.episode_seed(self.num_episodes)
        ep = run_episode(self.env, self, seed=seed, max_steps=c.max_decisions)
        scalars["time/episode_s"] = time.perf_counter() - t2
        scalars.update(model_checks.one_step_error(self.world, ep))
        if self.figures:
            dashboard.log_model_figures(self, ep, self.num_episodes + 1)
        scalars.update(self.search.horizon_returns(self.policy.get_flat(), ep, engine))
        self._add_episode(ep, scalars)

    def _on_generation(self, entry: dict[str, Any]) -> None:
        self.generations += 1
        if self.logger is not None:
            self.logger.generation(self.generations, entry["fitness"], entry["sigma"])
        if self.callback is not None:
            self.callback("generation", {"episode": self.num_episodes, **entry})

    def _normalise_policy_inputs(self) -> None:
        if isinstance(self.policy, MLPPolicy):  # a user's module gets the raw states
            keep = self.num_episodes > self.config.random_episodes  # after a policy episode
            self.policy.normalise_to_data(self.world.dataset()[0], keep_function=keep)

    def _add_episode(self, ep: Episode, scalars: dict[str, Any]) -> None:
        self.world.add_episode(ep)
        self.num_episodes += 1
        before = self.history[-1]["rollout/env_steps"] if self.history else 0
        env_steps = before + ep.env_steps
        info: dict[str, Any] = {
            "episode": self.num_episodes,
            "return": ep.total_return,
            "steps": ep.env_steps,
            "rollout/episode_return": ep.total_return,
            "rollout/episode_steps": ep.env_steps,
            "rollout/episode_decisions": ep.steps,
            "rollout/env_steps": env_steps,
            **scalars,
        }
        n = self.config.eval_episodes
        if n > 0:
            t0 = time.perf_counter()
            res = self.evaluate(n)
            info.update(
                {
                    "eval/mean_return": res.mean,
                    "eval/std_return": res.std,
                    "time/eval_s": time.perf_counter() - t0,
                }
            )
        self.history.append(info)
        if self.logger is not None:
            self.logger.episode(self.num_episodes, info, env_steps=env_steps)
        if self.callback is not None:
            self.callback("episode", info)

    def evaluate(self, episodes: int | None = None) -> EvalResult:
        """The evaluation after every real episode, on demand: ``episodes`` (default
        ``config.eval_episodes``) episodes of the current policy on the fixed evaluation seeds,
        deterministic actions, as long as a real episode (``config.max_decisions``), in
        lockstep on separate envs of the task where it can make them. A reloaded checkpoint
        gives the logged ``eval/mean_return`` of its last episode."""
        n = self.config.eval_episodes if episodes is None else as_int("episodes", episodes, 1)
        if n < 1:
            raise ValueError("evaluate: config.eval_episodes is 0; pass episodes >= 1")
        if self.task.can_make_env and len(self._eval_envs) < n:
            self._eval_envs += [
                with_action_repeat(self.task.make_env(), self.config.action_repeat)
                for _ in range(n - len(self._eval_envs))
            ]
        return evaluate(
            self,
            self.env,
            episodes=n,
            max_steps=self.config.max_decisions,
            envs=self._eval_envs or None,
        )

    def close(self) -> None:
        """Stop the rollout worker processes (``workers > 1``); a later epoch starts new ones."""
        if self._pool is not None:
            self._pool.close()
            self._pool = None

    # ------------------------------------------------------------------ persistence
    def save(self, path: str | os.PathLike) -> None:
        """Write the agent (config, models, embedding, policy, data, RNG states) atomically."""
        persistence.save_agent(self, Path(path))

    def checkpoint(self, directory: str | os.PathLike) -> Path:
        """Save to ``directory/checkpoint.pt``, keeping the previous one as a fallback."""
        return persistence.checkpoint(self, Path(directory))

    @classmethod
    def load(
        cls, path: str | os.PathLike, env: Any = None, **kwargs: Any
    ) -> BayesPolicySearchAgent:
        """Rebuild an agent saved by :meth:`save` (no code in the file can run). ``env``
        defaults to a new env of the saved id. What a checkpoint cannot hold (the user's env
        object, functions and policy module) must be passed again: a one-line error names
        what is missing."""
        return persistence.load_agent(cls, Path(path), env, **kwargs)

    @classmethod
    def resume(cls, directory: str | os.PathLike, **kwargs: Any) -> BayesPolicySearchAgent:
        """Load the newest readable checkpoint in ``directory``."""
        return persistence.resume(cls, Path(directory), **kwargs)
