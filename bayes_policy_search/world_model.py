"""The learned models of one task: dynamics and reward regressors (thesis 3.1), their data, the
reward-prior rule, the beliefs of real episodes and the belief embedding.

Algorithm 2, line 4 (``fit``) and lines 8-11 (``observe``, the BayesUpdate of a real step).
Dimension names: S state dim, A action dim, B lockstep episodes, K belief embedding size.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from copy import deepcopy
from typing import Any

import numpy as np
import torch
from torch import Tensor

from bayes_policy_search.belief import DenseBelief
from bayes_policy_search.belief_embedding import BeliefEmbedding
from bayes_policy_search.config import BPSConfig, RewardPrior
from bayes_policy_search.ensemble import EnsembleEngine
from bayes_policy_search.evaluation import Episode
from bayes_policy_search.models import blr, calibration
from bayes_policy_search.models.regressor import BLRRegressor
from bayes_policy_search.policy import PopulationPolicy
from bayes_policy_search.rollout import RolloutEngine
from bayes_policy_search.seeding import Seeds

RewardFn = Callable[[Tensor, Tensor, Tensor], Tensor]
_DATA_KEYS = ("obs", "act", "rew", "next")


@dataclasses.dataclass
class BeliefState:
    """What the agent's ``predict`` carries between steps, as SB3's recurrent policies carry
    their hidden state: the beliefs of ``n`` episodes, the fit they belong to, their last
    ``(s, a)``."""

    beliefs: list[DenseBelief]
    fit_count: int
    prev: tuple[Tensor, Tensor] | None = None

    @property
    def n(self) -> int:
        return self.beliefs[0].batch


@dataclasses.dataclass(frozen=True)
class StartStates:
    """Start states of imagined rollouts (:meth:`WorldModel.start_sampler`): ``(num,
    generator) -> (num, S)`` float64. ``start_state_fn`` draws the reset distribution (None:
    the real episodes' first states ``init (E, S)``, uniformly); ``round(num *
    visited_fraction)`` of them are then ``visited (V, S)`` states, where there are any."""

    start_state_fn: Callable[[int, torch.Generator], Tensor] | None
    init: Tensor | None
    visited: Tensor | None
    visited_fraction: float

    def __call__(self, num: int, generator: torch.Generator) -> Tensor:
        n_visited = round(num * self.visited_fraction) if self.visited is not None else 0
        n_init = num - n_visited
        parts = []
        if n_init > 0:
            if self.start_state_fn is not None:
                parts.append(self.start_state_fn(n_init, generator).to(torch.float64))
            elif self.init is None:
                raise ValueError("no start states yet: run an episode or give a start_state_fn")
            else:
                idx = torch.randint(len(self.init), (n_init,), generator=generator)
                parts.append(self.init[idx])
        if n_visited > 0:
            idx = torch.randint(len(self.visited), (n_visited,), generator=generator)
            parts.append(self.visited[idx])
        return torch.cat(parts, 0)


class WorldModel:
    """Dynamics (``[s, a] -> s'``) and, with ``config.reward == "learned"``, reward regressors
    on all real transitions so far.

    Args:
        state_dim, action_dim: S and A.
        config: a resolved config (``reward`` is "learned" or "known", ``reward_inputs`` "sa"
            or "sas"; the agent resolves "auto" and "task").
        seeds: the agent's random streams (features and embedding draw from their own).
        reward_fn: the known reward ``(s, a, s') -> r`` (used when the reward is known).
        terminal_fn, boundary_fn: where imagined particles end (the task's ``terminal_fn`` and
            ``boundary_fn``, used as ``config.imagined_termination`` and ``imagined_boundary``
            say).
        start_state_fn: ``(P, generator) -> (P, S)`` draws of the reset distribution; None:
            resample the observed initial states.
        state_low, state_high: the observation box (imagined states are clipped to it).
    """

    def __init__(
        self,
        state_dim: int,
        action_dim: int,
        config: BPSConfig,
        seeds: Seeds,
        *,
        reward_fn: RewardFn | None = None,
        terminal_fn: RewardFn | None = None,
        boundary_fn: RewardFn | None = None,
        start_state_fn: Callable[..., Tensor] | None = None,
        state_low: Tensor | None = None,
        state_high: Tensor | None = None,
    ) -> None:
        if config.incumbent_horizon == "episode":
            raise ValueError(
                "WorldModel needs incumbent_horizon as a number of steps: resolve 'episode' "
                "with tasks.resolve_episode_horizon(config, time_limit) (the agent does)"
            )
        c = self.config = config
        self.state_dim, self.action_dim = S, A = state_dim, action_dim
        self.seeds = seeds
        self.reward_fn, self.terminal_fn = reward_fn, terminal_fn
        self.boundary_fn = boundary_fn
        self.start_state_fn = start_state_fn
        self.state_low, self.state_high = state_low, state_high
        self.dynamics = BLRRegressor(
            S + A, S, c.features, shared_covariance=c.shared_covariance, delta=c.delta_targets,
            kernel=c.kernel, feature_sampling=c.feature_sampling,
            noise_std_floor=c.noise_std_floor, max_lengthscale=c.max_lengthscale,
            max_snr=c.max_snr, linear=c.linear_features, seed=seeds.int("dynamics_features"),
        )  # fmt: skip
        self.prior_rejected = False  # the hand-set reward prior, until the data reject it
        self.reward_model: BLRRegressor | None = None
        if c.reward == "learned":
            self.reward_model = self._make_reward_model(c.reward_prior)
        self.embedding: BeliefEmbedding | None = None
        if c.belief_input:
            K = c.belief_dim or S
            include = [True] + [False] * (self.reward_model is not None)
            gen = seeds.torch("embedding")
            self.embedding = BeliefEmbedding(self.models(), K, gen, include_mean=include)
        # the other feature draws (config.feature_draws - 1 pairs of dynamics and reward
        # regressors), refitted with the first's hyperparameters at every fit
        self.draws: list[tuple[BLRRegressor, BLRRegressor | None]] = []
        # copies of the models of the fit the running policy was chosen under, whose
        # posteriors its belief input tracks (config.incumbent_own_fit); None: the current fit
        self.policy_models: list[BLRRegressor] | None = None
        self.policy_prior_rejected = False  # whether that fit's reward prior was rejected
        self.data: dict[str, list[np.ndarray]] = {k: [] for k in _DATA_KEYS}
        # env steps of each stored transition (Episode.step_env_steps), for full_steps
        self.step_env_steps: list[np.ndarray] = []
        self.fitted = False
        self.fit_episodes = 0  # episodes the current fit has seen
        # held-out recalibration scales per model and output group (config.
        # variance_recalibration); ones: the fitted posteriors as they are
        self.variance_scale = {
            "dynamics": torch.ones(self.dynamics.num_groups, dtype=torch.float64),
            "reward": torch.ones(1, dtype=torch.float64),
        }
        scale = c.terminal_reward_scale
        # (mean, variance) of the terminal bonus: its prior until terminal steps are seen
        self.terminal_bonus = None if scale is None else (float(scale), float(scale) ** 2)
        # the largest reward the learned reward model was fitted on: the cap of
        # config.reward_optimism (None until a fit)
        self.reward_seen_max: float | None = None

    # ------------------------------------------------------------------ models and data
    def models(self) -> list[BLRRegressor]:
        return [self.dynamics] + ([self.reward_model] if self.reward_model is not None else [])

    def belief_models(self) -> list[BLRRegressor]:
        """The models whose posteriors the policy's belief input tracks: the fit the running
        policy was chosen under (:meth:`choose_policy_models`), else the current fit."""
        return self.models() if self.policy_models is None else self.policy_models

    def choose_policy_models(self, kept_incumbent: bool) -> None:
        """After a policy search: a newly chosen policy's belief input tracks (copies of) the
        current fit; a kept incumbent's keeps the fit it was chosen under, so that it behaves
        as when it was chosen and as the incumbent check judged it
        (``config.incumbent_own_fit``; off: every policy's input tracks the current fit).
        Not in the thesis, whose Algorithm 2 keeps no policy from one epoch to the next."""
        if not (self.config.incumbent_own_fit and self.embedding is not None):
            return
        if kept_incumbent and self.policy_models is not None:
            return
        self.policy_models = [deepcopy(m) for m in self.models()]
        self.policy_prior_rejected = self.prior_rejected

    @property
    def belief_dim(self) -> int:
        return 0 if self.embedding is None else self.embedding.dim

    def _make_reward_model(self, prior: RewardPrior | None) -> BLRRegressor:
        """The reward regressor: hand-set hyperparameters (``prior``, raw reward units: no
        target standardisation) or LML-fitted ones."""
        c, S, A = self.config, self.state_dim, self.action_dim
        r_in = S + A + (S if c.reward_inputs == "sas" else 0)
        if prior is None:
            extra: dict[str, Any] = {
                "noise_std_floor": c.noise_std_floor,
                "max_lengthscale": c.reward_max_lengthscale,
                "max_snr": c.max_snr,
                "linear": c.reward_linear_features,
                "center_targets": c.reward_prior_mean == "data",
            }
        else:
            extra = {
                "lengthscale": prior.lengthscale,
                "signal_std": prior.signal_std,
                "noise_std": prior.noise_std,
                "prior_std": prior.prior_std,
                "normalize_targets": False,
            }
        seed = self.seeds.int("reward_features")
        return BLRRegressor(
            r_in, 1, c.reward_features, kernel=c.kernel, feature_sampling=c.feature_sampling,
            seed=seed, **extra,
        )  # fmt: skip

    def reward_input(self, x: Tensor, s_next: Tensor) -> Tensor:
        """The learned reward's input: ``[s, a]`` or ``[s, a, s']``."""
        return x if self.config.reward_inputs == "sa" else torch.cat([x, s_next], -1)

    def add_episode(self, ep: Episode) -> None:
        k = self.config.action_repeat
        steps = ep.step_env_steps if ep.step_env_steps is not None else np.full(ep.steps, k)
        steps = np.asarray(steps, dtype=np.int64).reshape(-1)
        if len(steps) != ep.steps:  # checked before anything is stored
            raise ValueError(
                f"Episode.step_env_steps has {len(steps)} entries for {ep.steps} steps; give one "
                "per transition, or None"
            )
        for key, arr in zip(
            _DATA_KEYS, (ep.observations, ep.actions, ep.rewards, ep.next_observations)
        ):
            self.data[key].append(np.asarray(arr, dtype=np.float64))
        self.step_env_steps.append(steps)

    def _recalibrate(self) -> None:
        """Held-out variance scales of the fitted models on the episodes they have not seen
        (models/calibration.py), before they are refitted."""
        k_max = self.config.variance_recalibration
        full = self.full_steps()[sum(len(r) for r in self.data["rew"][: self.fit_episodes]) :]
        obs, act, rew, nxt = (
            torch.as_tensor(np.concatenate(self.data[k][self.fit_episodes :], 0))[full]
            for k in _DATA_KEYS
        )
        x = torch.cat([obs, act], -1)
        scale = self.variance_scale
        scale["dynamics"] = calibration.heldout_scale(
            self.dynamics, x, nxt, current=scale["dynamics"], max_scale=k_max
        )
        if self.reward_model is not None:
            xr, y = self.reward_input(x, nxt), rew.reshape(-1, 1)
            if self.terminal_bonus is not None:  # the step model is of non-terminal steps
                keep = ~torch.as_tensor(self.terminal_fn(obs, act, nxt)).bool().reshape(-1)
                xr, y = xr[keep], y[keep]
            if len(y):
                scale["reward"] = calibration.heldout_scale(
                    self.reward_model, xr, y, current=scale["reward"], max_scale=k_max
                )

    def _temper(self, out: dict[str, float]) -> None:
        """Temper the fresh fits by the recalibration scales (and log the scales)."""
        for name, model in (("dynamics", self.dynamics), ("reward", self.reward_model)):
            if model is None:
                continue
            k = self.variance_scale[name]
            others = [d[0] if name == "dynamics" else d[1] for d in self.draws]
            for m in [model, *others]:
                assert m is not None
                m.posterior = blr.temper(m._require_posterior(), k.pow(2))
            for g, v in enumerate(k.tolist()):
                out[f"model/{name}_variance_scale/{g}"] = v

    @property
    def num_episodes(self) -> int:
        return len(self.data["obs"])

    def dataset(self) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """All transitions: ``obs (N, S)``, ``act (N, A)``, ``rew (N,)``, ``next (N, S)``."""
        cat = {k: torch.as_tensor(np.concatenate(v, 0)) for k, v in self.data.items()}
        return cat["obs"], cat["act"], cat["rew"], cat["next"]

    def full_steps(self) -> Tensor:
        """``(N,)`` bool over :meth:`dataset`: the transitions that ran the whole
        ``config.action_repeat`` env steps. Under an action repeat of k an episode that ends
        inside a held action ends with a shorter transition, which the models of k-step
        transitions would take for a k-step one: it is left out of the dynamics fit and the
        step reward model (a terminal bonus still sees its reward). All true for k = 1."""
        k = self.config.action_repeat
        n = sum(len(r) for r in self.data["rew"])
        if len(self.step_env_steps) != self.num_episodes:  # data stored by hand: all full
            return torch.ones(n, dtype=torch.bool)
        return torch.as_tensor(np.concatenate([np.zeros(0, np.int64), *self.step_env_steps]) == k)

    def smooth_steps(self, obs: Tensor, act: Tensor, nxt: Tensor) -> Tensor:
        """``(N,)`` bool: the transitions the dynamics model is fitted on. With
        ``config.imagined_boundary``, those that reach the task's boundary (a cart at its
        rail's end) are left out: imagined particles end there, so the smooth model is never
        asked to predict past it, and a wall's impact (a cart stopped dead in one step) fitted
        as a smooth function wrecks the fit everywhere else (docs/findings.md). Not in the
        thesis. If every transition is at the boundary, all are kept."""
        keep = torch.ones(len(obs), dtype=torch.bool)
        if self.config.imagined_boundary and self.boundary_fn is not None:
            keep = ~torch.as_tensor(self.boundary_fn(obs, act, nxt)).bool().reshape(-1)
            if not keep.any():
                keep = torch.ones(len(obs), dtype=torch.bool)
        return keep

    # ------------------------------------------------------------------ fit (Algorithm 2, 4)
    def fit(self) -> dict[str, float]:
        """Fit the dynamics (and reward) models on all data; returns ``model/*`` scalars.

        The reward-prior rule (``config.reward_prior_check``, not in the thesis): with a
        hand-set ``reward_prior``, once an observed reward lies more than that many predictive
        sds from the hand-set model fitted on all data, the data have rejected the prior, and
        from then on the reward hyperparameters are fitted by LML."""
        c = self.config
        if c.variance_recalibration is not None and self.fitted:
            if self.num_episodes > self.fit_episodes:  # the newest: not seen by these fits
                self._recalibrate()
        obs, act, rew, nxt = self.dataset()
        x = torch.cat([obs, act], -1)
        smooth, full = self.smooth_steps(obs, act, nxt), self.full_steps()
        fitted = smooth & full if bool((smooth & full).any()) else smooth  # never an empty fit
        fit = self.dynamics.fit(x[fitted], nxt[fitted], iterations=c.fit_iterations)
        out = {"model/dynamics_fit_nll": fit.nll_per_point}
        reward_data = None
        if c.imagined_boundary:
            out["model/dynamics_boundary_steps"] = float((~smooth).sum())
        if self.reward_model is not None:
            xr, y = self.reward_input(x, nxt), rew.unsqueeze(-1)
            ends = None
            if c.terminal_reward_scale is not None:  # the step model sees non-terminal steps
                ends = torch.as_tensor(self.terminal_fn(obs, act, nxt)).bool().reshape(-1)
                xr_end, rew_end = xr[ends], rew[ends]
                full = full & ~ends
            else:
                full = full if bool(full.any()) else torch.ones_like(full)
            if not bool(full.all()):
                xr, y, rew = xr[full], y[full], rew[full]
            hand_set = c.reward_prior is not None and not self.prior_rejected
            fit = self.reward_model.fit(
                xr, y, fit_hyperparameters=not hand_set, iterations=c.fit_iterations
            )
            if hand_set and c.reward_prior_check is not None:
                mean, var = self.reward_model.predict(xr)
                z = float(((rew - mean[:, 0]).abs() / var[:, 0].sqrt()).max())
                out["model/reward_prior_max_residual"] = z
                if z > c.reward_prior_check:
                    self.prior_rejected = True
                    self.reward_model = self._make_reward_model(None)
                    fit = self.reward_model.fit(xr, y, iterations=c.fit_iterations)
            out["model/reward_fit_nll"] = fit.nll_per_point
            self.reward_seen_max = float(y.max())
            reward_data = (xr, y)
            if c.reward_prior is not None:
                out["model/reward_prior_rejected"] = float(self.prior_rejected)
            if ends is not None:
                mean, var = self.reward_model.predict(xr_end)
                self.terminal_bonus = terminal_bonus_posterior(
                    rew_end - mean[:, 0], var[:, 0], c.terminal_reward_scale
                )
                out["model/terminal_bonus_mean"] = self.terminal_bonus[0]
                out["model/terminal_bonus_sd"] = math.sqrt(self.terminal_bonus[1])
                out["model/terminal_steps"] = float(ends.sum())
        self._fit_draws(x[fitted], nxt[fitted], reward_data)
        if c.variance_recalibration is not None:
            self._temper(out)
        self.fitted, self.fit_episodes = True, self.num_episodes
        return out

    def _draw_seeds(self) -> np.ndarray:
        """``(E - 1, 2)`` feature seeds of the other draws' dynamics and reward models."""
        rng = np.random.default_rng(self.seeds.int("feature_draws"))
        return rng.integers(0, 2**62, size=(self.config.feature_draws - 1, 2))

    def _fit_draws(self, x: Tensor, y: Tensor, reward_data: tuple[Tensor, Tensor] | None) -> None:
        """Refit the other feature draws (``config.feature_draws``) on the data the first was
        fitted on, with its hyperparameters (ensemble.py)."""
        self.draws = []
        for seed_dyn, seed_rew in self._draw_seeds():
            dyn = self.dynamics.redrawn(int(seed_dyn))
            dyn.fit(x, y, fit_hyperparameters=False)
            rew = None
            if self.reward_model is not None:
                assert reward_data is not None
                rew = self.reward_model.redrawn(int(seed_rew))
                rew.fit(*reward_data, fit_hyperparameters=False)
            self.draws.append((dyn, rew))

    # ------------------------------------------------------------------ imagined rollouts
    def rollout_engine(
        self,
        policy: PopulationPolicy,
        horizon: int,
        device: torch.device,
        input_models: list[BLRRegressor] | None = None,
        optimistic: bool = True,
    ) -> RolloutEngine | EnsembleEngine:
        """The batched rollout engine (thesis eq. 3.3) on the fitted models; with
        ``config.feature_draws`` > 1, an :class:`EnsembleEngine` over the draws. With
        ``input_models``, the policy's belief input tracks those models' posteriors
        (:class:`RolloutEngine`). ``optimistic=False`` leaves out ``config.reward_optimism``'s
        bonus: the models' own prediction of a return, for diagnostics."""
        engines = [
            self._engine(dyn, rew, policy, horizon, device, input_models, optimistic)
            for dyn, rew in [(self.dynamics, self.reward_model), *self.draws]
        ]
        if len(engines) != self.config.feature_draws:
            raise RuntimeError("the feature draws are not fitted: call fit() first")
        return engines[0] if len(engines) == 1 else EnsembleEngine(engines)

    def _engine(
        self,
        dynamics: BLRRegressor,
        reward_model: BLRRegressor | None,
        policy: PopulationPolicy,
        horizon: int,
        device: torch.device,
        input_models: list[BLRRegressor] | None = None,
        optimistic: bool = True,
    ) -> RolloutEngine:
        c = self.config
        optimism = self._reward_optimism(reward_model) if optimistic else None
        return RolloutEngine(
            dynamics, policy, horizon=horizon, gamma=c.gamma, reward_model=reward_model,
            reward_fn=self.reward_fn if reward_model is None else None,
            reward_inputs=c.reward_inputs, sample_reward=c.sample_reward,
            aleatoric=c.imagined_noise == "predictive",
            track_belief=c.belief_tracking, embedding=self.embedding, state_low=self.state_low,
            state_high=self.state_high,
            terminal_fn=self.terminal_fn if c.imagined_termination else None,
            boundary_fn=self.boundary_fn if c.imagined_boundary else None,
            terminal_bonus=self.terminal_bonus, reward_optimism=optimism,
            dtype=torch.float64 if c.rollout_dtype == "float64" else torch.float32, device=device,
            input_models=input_models,
        )  # fmt: skip

    def _reward_optimism(self, reward_model: BLRRegressor | None) -> tuple[float, float] | None:
        """``(beta, cap)`` of ``config.reward_optimism`` for an engine on ``reward_model``."""
        beta = self.config.reward_optimism
        if beta == 0 or reward_model is None:
            return None
        if self.reward_seen_max is None:
            raise RuntimeError("reward_optimism caps at the rewards seen: call fit() first")
        return beta, self.reward_seen_max

    @property
    def horizon(self) -> int:
        """This epoch's fitness horizon H: ``config.horizon``, or with ``config.horizon_max``
        the longest real policy episode so far (decisions; random episodes excluded), clipped
        to [``horizon``, ``horizon_max``]."""
        c = self.config
        if c.horizon_max is None:
            return c.horizon
        longest = max((len(o) for o in self.data["obs"][c.random_episodes :]), default=0)
        return min(max(longest, c.horizon), c.horizon_max)

    def search_engines(
        self, policy: PopulationPolicy, device: Any = "cpu"
    ) -> tuple[RolloutEngine | EnsembleEngine, RolloutEngine | EnsembleEngine]:
        """The engines of one epoch's search: the fitness over H steps (:attr:`horizon`), and
        the incumbent check's judge over ``config.incumbent_horizon`` steps (the same engine
        where equal)."""
        c = self.config
        H = self.horizon
        engine = self.rollout_engine(policy, H, device)
        if not c.incumbent_horizon or c.incumbent_horizon == H:
            return engine, engine
        return engine, self.rollout_engine(policy, c.incumbent_horizon, device)

    def incumbent_engine(
        self, policy: PopulationPolicy, device: Any = "cpu"
    ) -> RolloutEngine | EnsembleEngine | None:
        """The incumbent check's engine for the running policy, whose belief input tracks
        the fit it was chosen under (``config.incumbent_own_fit``); None where that is the
        judge itself (option off, no belief input, or no policy chosen yet)."""
        if self.policy_models is None:
            return None
        horizon = self.config.incumbent_horizon or self.horizon
        return self.rollout_engine(policy, horizon, device, self.policy_models)

    def last_episode_return(self, horizon: int) -> tuple[Tensor, float] | None:
        """The last real episode's start state ``(S,)`` and its discounted return over its
        first ``horizon`` steps (``config.incumbent_bias_correction``). None where the episode
        is shorter than ``horizon`` and did not end at the task's termination that imagined
        particles end at (``config.imagined_termination``): an imagined rollout from its start
        would then run steps the real one did not."""
        obs, act, rew, nxt = (self.data[k][-1] for k in _DATA_KEYS)
        if len(rew) < horizon:
            c = self.config
            if not (c.imagined_termination and self.terminal_fn is not None):
                return None
            last = [torch.as_tensor(a[-1:]) for a in (obs, act, nxt)]
            if not bool(torch.as_tensor(self.terminal_fn(*last)).reshape(-1)[0]):
                return None
        r = rew[:horizon]
        real = float(np.sum(r * self.config.gamma ** np.arange(len(r))))
        return torch.as_tensor(obs[0], dtype=torch.float64), real

    def sample_start_states(self, num: int, generator: torch.Generator) -> Tensor:
        """``(num, S)`` start states of imagined rollouts: :meth:`start_sampler` drawn now."""
        return self.start_sampler()(num, generator)

    def start_sampler(self) -> StartStates:
        """The start states of imagined rollouts on today's data, as a picklable sampler
        (worker processes draw from it): draws of the reset distribution (Algorithm 2, line
        2), of which a fraction ``config.visited_starts`` are replaced by states the policy
        visited in its real episodes (random episodes excluded) at step H (:attr:`horizon`) or
        later: the states that reset starts do not reach within the horizon. Until a policy
        episode lasts past H, every start is a reset draw."""
        c = self.config
        late = [o[self.horizon :] for o in self.data["obs"][c.random_episodes :]]
        policy_obs = [o for o in late if len(o)]
        init = None
        if self.start_state_fn is None and self.data["obs"]:
            init = torch.as_tensor(np.stack([o[0] for o in self.data["obs"]]))
        visited = torch.as_tensor(np.concatenate(policy_obs, 0)) if policy_obs else None
        return StartStates(self.start_state_fn, init, visited, c.visited_starts)

    # ------------------------------------------------------------------ real-episode beliefs
    def initial_beliefs(self, batch: int | None = None) -> list[DenseBelief]:
        """The fitted posteriors of :meth:`belief_models`, one belief per model (``batch``
        lockstep episodes)."""
        return [DenseBelief(m, batch=batch) for m in self.belief_models()]

    @torch.no_grad()
    def observe(self, beliefs: list[DenseBelief], s: Tensor, a: Tensor, s_next: Tensor) -> None:
        """BayesUpdate of real-episode beliefs with transitions ``(B, S), (B, A), (B, S)``
        (Algorithm 2, lines 8-11). The dynamics belief takes ``(x, s')``; the reward belief,
        whose reward the SB3 ``predict`` interface never sees, updates its covariance at the
        input (:meth:`DenseBelief.observe_input`), which is all of it the embedding uses."""
        x = torch.cat([s, a], -1)
        dyn = beliefs[0]
        t = dyn.model.targets(x, s_next)
        dyn.observe_raw(x if dyn.batched else x[0], t if dyn.batched else t[0])
        if len(beliefs) > 1:
            xr = self.reward_input(x, s_next)
            beliefs[1].observe_input(xr if beliefs[1].batched else xr[0])

    def step_belief(
        self, state: BeliefState | None, episode_start: Any, s: Tensor, fit_count: int
    ) -> BeliefState:
        """The belief state carried by ``predict`` (SB3's recurrent-state way), moved to the
        observations ``s (n, S)``: fresh at the fitted posterior when ``state`` is None; else
        updated with the transition from its last ``(s, a)`` to ``s``, and reset where
        ``episode_start (n,)`` is True. Updated in place and returned."""
        n = s.shape[0]
        if state is None:
            return BeliefState(self.initial_beliefs(batch=n), fit_count)
        if not isinstance(state, BeliefState) or state.fit_count != fit_count or state.n != n:
            raise ValueError(
                "state must be what predict returned for these episodes since the last fit; "
                "pass state=None to start afresh"
            )
        starts = torch.zeros(n, dtype=torch.bool)
        if episode_start is not None:
            starts = torch.as_tensor(np.asarray(episode_start, dtype=bool).reshape(-1)).expand(n)
        if state.prev is not None:
            self.observe(state.beliefs, state.prev[0], state.prev[1], s)
        if bool(starts.any()):
            for b in state.beliefs:
                b.reset_rows(starts)
        return state

    def policy_belief_input(
        self, state: BeliefState | None, episode_start: Any, s: Tensor, fit_count: int
    ) -> tuple[Tensor | None, BeliefState | None]:
        """The policy's belief input at the observations ``s (n, S)`` and the carried state
        (:meth:`step_belief`): None and None with belief input off; zeros and None before the
        first fit (no posterior yet)."""
        if self.embedding is None:
            return None, state
        if not self.fitted:
            return torch.zeros(s.shape[0], self.belief_dim, dtype=torch.float64), None
        state = self.step_belief(state, episode_start, s, fit_count)
        return self.embed(state.beliefs), state

    def embed(self, beliefs: list[DenseBelief]) -> Tensor:
        """``(B, K)`` embeddings of real-episode beliefs."""
        assert self.embedding is not None
        with torch.no_grad():
            return self.embedding(beliefs).to(torch.float64)

    # ------------------------------------------------------------------ persistence
    def state_dict(self) -> dict[str, Any]:
        return {
            "dynamics": self.dynamics.state_dict(),
            "reward_model": None if self.reward_model is None else self.reward_model.state_dict(),
            "prior_rejected": self.prior_rejected,
            "embedding": None if self.embedding is None else self.embedding.state_dict(),
            "data": {k: [torch.as_tensor(a) for a in v] for k, v in self.data.items()},
            "step_env_steps": [torch.as_tensor(a) for a in self.step_env_steps],
            "fitted": self.fitted,
            "terminal_bonus": self.terminal_bonus,
            "reward_seen_max": self.reward_seen_max,
            "variance_scale": dict(self.variance_scale),
            "fit_episodes": self.fit_episodes,
            "draws": [
                (d.state_dict(), None if r is None else r.state_dict()) for d, r in self.draws
            ],
            "policy_models": None
            if self.policy_models is None
            else [m.state_dict() for m in self.policy_models],
            "policy_prior_rejected": self.policy_prior_rejected,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.dynamics.load_state_dict(state["dynamics"])
        if self.reward_model is not None:
            self.prior_rejected = bool(state["prior_rejected"])
            if self.prior_rejected:
                self.reward_model = self._make_reward_model(None)
            self.reward_model.load_state_dict(state["reward_model"])
        if self.embedding is not None:
            self.embedding.load_state_dict(state["embedding"])
        self.data = {k: [t.numpy() for t in state["data"][k]] for k in _DATA_KEYS}
        # checkpoints from before it: every transition taken as a full one, as they were
        k = self.config.action_repeat
        stored = state.get("step_env_steps") or [np.full(len(r), k) for r in self.data["rew"]]
        self.step_env_steps = [np.asarray(t, dtype=np.int64) for t in stored]
        self.fitted = bool(state["fitted"])
        # checkpoints from before the recalibration: scales of one, nothing held out
        if "variance_scale" in state:
            self.variance_scale = {k: v.clone() for k, v in state["variance_scale"].items()}
        self.fit_episodes = int(state.get("fit_episodes", len(self.data["obs"])))
        if state.get("terminal_bonus") is not None:
            self.terminal_bonus = tuple(float(v) for v in state["terminal_bonus"])
        seen = state.get("reward_seen_max")  # none in checkpoints from before reward_optimism
        self.reward_seen_max = None if seen is None else float(seen)
        self.policy_models = None
        self.policy_prior_rejected = bool(state.get("policy_prior_rejected", False))
        saved_models = state.get("policy_models")  # none before config.incumbent_own_fit
        if saved_models is not None:
            models = [deepcopy(self.dynamics)]
            if self.reward_model is not None:
                prior = None if self.policy_prior_rejected else self.config.reward_prior
                models.append(self._make_reward_model(prior))
            if len(models) != len(saved_models):
                raise ValueError(
                    f"the checkpoint's policy input holds {len(saved_models)} models but this "
                    f"config has {len(models)}: load it with the config it was saved with"
                )
            for m, m_state in zip(models, saved_models):
                m.load_state_dict(m_state)
            self.policy_models = models
        self.draws = []
        saved = state.get("draws", [])  # none in checkpoints from before feature_draws
        if saved:
            if len(saved) != self.config.feature_draws - 1:
                raise ValueError(
                    f"the checkpoint holds {len(saved) + 1} feature draws but the config "
                    f"asks for {self.config.feature_draws}"
                )
            for (seed_dyn, seed_rew), (dyn_state, rew_state) in zip(self._draw_seeds(), saved):
                dyn = self.dynamics.redrawn(int(seed_dyn))
                dyn.load_state_dict(dyn_state)
                rew = None
                if self.reward_model is not None:
                    rew = self.reward_model.redrawn(int(seed_rew))
                    rew.load_state_dict(rew_state)
                self.draws.append((dyn, rew))


def terminal_bonus_posterior(
    residuals: Tensor, variances: Tensor, scale: float
) -> tuple[float, float]:
    """Posterior ``(mean, variance)`` of the terminal bonus ``b`` (``config.
    terminal_reward_scale``; not in the thesis): prior ``N(scale, scale^2)``, optimistic (an
    ending not yet seen is taken to pay what the task can pay), and each real terminal step's
    reward residual from the step model ``e_i = b + eps_i``, ``eps_i ~ N(0, v_i)`` with ``v_i``
    the step model's predictive variance there (noise included). Conjugate Gaussian: precision
    ``1 / scale^2 + sum 1 / v_i``, mean ``(1 / scale + sum e_i / v_i) / precision``.

    Why optimistic: the fitness is the mean over particles, so a zero-mean prior pays an
    unseen ending nothing on average, and on MountainCar seed 0 the policy never left the
    valley (imagined returns about 0 for 8 episodes)."""
    e = residuals.double().reshape(-1)
    v = variances.double().reshape(-1).clamp_min(1e-12)
    scale = float(scale)
    precision = 1.0 / scale**2 + float((1.0 / v).sum())
    return (1.0 / scale + float((e / v).sum())) / precision, 1.0 / precision
