"""Tasks: one object per environment with everything the method needs beyond its spaces.

A :class:`Task` holds the env factory (a gymnasium id with ``gymnasium.make`` keyword arguments,
or a user's own factory), the reward as a torch function where it is known, the termination
function, the reset distribution, the reward shaping the thesis applies (InvertedPendulum,
4.2), which inputs the reward depends on, the target state of the baselines' saturating cost
(PILCO, thesis 4.3) and the thesis settings (chapter 4) as config overrides. Shaping is applied
by :meth:`Task.wrap`, the same way to an env the task makes and to an env object a user passes.

    task = get_task("Pendulum-v1", g=12.0)        # a thesis task with make kwargs
    task = Task.from_env(env, reward_fn=my_reward, terminal_fn=my_done)   # a user's env

Function signatures (leading dims broadcast, pure torch, any float dtype):
``reward_fn(s, a, s_next) -> r (...,)``, ``terminal_fn(s, a, s_next) -> (...,) bool``,
``start_state_fn(P, generator) -> (P, S)`` float64 CPU draws of the reset observation.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

import gymnasium
import numpy as np
from torch import Tensor

from bayes_policy_search.config import BPSConfig
from bayes_policy_search.envs import rewards
from bayes_policy_search.envs.registry import check_env_spaces, make_env, resolve_id
from bayes_policy_search.envs.wrappers import ShapedRewardWrapper

RewardFn = Callable[[Tensor, Tensor, Tensor], Tensor]
TerminalFn = Callable[[Tensor, Tensor, Tensor], Tensor]
StartStateFn = Callable[..., Tensor]

__all__ = [
    "THESIS_TASKS",
    "Task",
    "check_task_functions",
    "episode_decisions",
    "get_task",
    "resolve_config",
    "resolve_episode_horizon",
    "resolve_task",
    "thesis_config",
    "time_limit_of",
]


# the settings of the incumbent check that keep_incumbent=False turns off (BPSConfig refuses
# them without it)
_INCUMBENT_CHECK_SETTINGS = (
    "incumbent_margin",
    "incumbent_tolerance",
    "incumbent_own_fit",
    "incumbent_bias_correction",
)


def _frozen(d: Mapping[str, Any] | None) -> Mapping[str, Any]:
    return MappingProxyType(dict(d or {}))


@dataclass(frozen=True)
class Task:
    """What the library knows about one environment (see the module docstring)."""

    env_id: str
    """gymnasium id (or, for a user's env without one, its class name)"""
    make_kwargs: Mapping[str, Any] = field(default_factory=dict)
    """keyword arguments of ``gymnasium.make`` (e.g. Pendulum's ``g=12.0``)"""
    reward_fn: RewardFn | None = None
    """the task's reward as a torch function of ``(s, a, s_next)``; None: unknown"""
    terminal_fn: TerminalFn | None = None
    """the env's ``terminated`` as a torch function of ``(s, a, s_next)``; None: unknown"""
    boundary_fn: TerminalFn | None = None
    """``(s, a, s_next) -> bool``: the particle has reached a hard limit of the env that the
    smooth dynamics model cannot learn (the PyBullet carts' rail ends); imagined particles end
    there (``BPSConfig.imagined_boundary``). Not a termination of the env; None: none"""
    start_state_fn: StartStateFn | None = None
    """draws of the reset distribution; None: resample the observed initial states"""
    reward_inputs: str = "sas"
    """which arguments the reward depends on: "sa" or "sas" (the learned reward's inputs)"""
    shaped: bool = False
    """the env's own reward is replaced by ``reward_fn`` (thesis 4.2: InvertedPendulum)"""
    target_state: tuple[float, ...] | None = None
    """(S,) goal of the baselines' saturating cost ``1 - exp(-|W (x - x*)|^2 / (2 w^2))``"""
    cost_weights: tuple[float, ...] | None = None
    """(S,) diagonal of W in that cost (0 drops a dimension, e.g. a velocity); None: ones"""
    cost_width: float = 0.5
    """w in that cost"""
    solved_threshold: float | None = None
    """the evaluation return that counts as solved (logged as episodes to threshold)"""
    settings: Mapping[str, Any] = field(default_factory=dict)
    """the thesis settings of this task: overrides of :class:`BPSConfig`'s defaults"""
    env_factory: Callable[[], gymnasium.Env] | None = None
    """builds a fresh env without shaping (None with an id: ``gymnasium.make(env_id, **kw)``)"""
    user_reward: bool = False
    """``reward_fn`` came from the user (then the reward is known unless the config says)"""
    user_terminal: bool = False
    """``terminal_fn`` came from the user (then imagined rollouts end where it says)"""
    user_boundary: bool = False
    """``boundary_fn`` came from the user (then imagined rollouts end at it)"""
    rebuildable: bool = True
    """whether fresh envs of this task can be built; False for a user's env object behind a
    wrapper that gymnasium cannot recreate from the env's spec (one that does not record its
    constructor arguments): the env is then used as it is, evaluation included"""

    def __post_init__(self) -> None:
        if self.reward_inputs not in ("sa", "sas"):
            raise ValueError(
                f"Task({self.env_id!r}): reward_inputs must be 'sa' or 'sas', received "
                f"{self.reward_inputs!r}; use 'sas' when the reward depends on s_next"
            )
        if self.shaped and self.reward_fn is None:
            raise ValueError(f"Task({self.env_id!r}): shaped=True needs a reward_fn")
        for name in ("reward_fn", "terminal_fn", "boundary_fn", "start_state_fn", "env_factory"):
            value = getattr(self, name)
            if value is not None and not callable(value):
                raise ValueError(
                    f"Task({self.env_id!r}): {name} must be callable or None, received "
                    f"{type(value).__name__}"
                )
        object.__setattr__(self, "make_kwargs", _frozen(self.make_kwargs))
        object.__setattr__(self, "settings", _frozen(self.settings))
        for name in ("target_state", "cost_weights"):
            value = getattr(self, name)
            if value is not None:
                arr = np.asarray(value, dtype=np.float64).reshape(-1)
                if not np.all(np.isfinite(arr)):
                    raise ValueError(f"Task({self.env_id!r}): {name} must be finite")
                object.__setattr__(self, name, tuple(float(v) for v in arr))

    # ------------------------------------------------------------------ envs
    def make_env(self) -> gymnasium.Env:
        """A fresh env of this task, shaped where the task shapes."""
        if not self.rebuildable:
            raise ValueError(
                f"cannot build a fresh {self.env_id!r}: the env object's wrappers cannot be "
                "recreated from its spec; give them gymnasium.utils.RecordConstructorArgs"
            )
        if self.env_factory is not None:
            env = self.env_factory()
            check_env_spaces(env)
        else:
            env = make_env(self.env_id, **self.make_kwargs)
        return self.wrap(env)

    @property
    def can_make_env(self) -> bool:
        """Whether :meth:`make_env` can build more envs (an id or a factory is known)."""
        if not self.rebuildable:
            return False
        return self.env_factory is not None or self.env_id in gymnasium.registry

    def wrap(self, env: gymnasium.Env) -> gymnasium.Env:
        """``env`` with this task's shaping applied (unchanged if it has none, or already)."""
        if not self.shaped or _is_shaped(env):
            return env
        return ShapedRewardWrapper(env, self.reward_fn)

    # ------------------------------------------------------------------ config
    def config(self, **overrides: Any) -> BPSConfig:
        """The thesis settings of this task with ``overrides`` (fields of BPSConfig). A
        nested config given as a dict (``cmaes={"generations": 30}``) is merged into the
        task's own, so the task's other settings of it stay; an object replaces it whole.
        ``keep_incumbent=False`` drops the task's settings of the incumbent check it turns
        off (Pendulum's ``incumbent_margin``, InvertedPendulum's ``incumbent_tolerance``)."""
        merged = dict(self.settings)
        if overrides.get("keep_incumbent") is False:  # no check: the task's refinements of it
            for key in _INCUMBENT_CHECK_SETTINGS:  # go too (the user's own are still errors)
                merged.pop(key, None)
        for key, value in overrides.items():
            own = merged.get(key)
            if isinstance(value, Mapping) and isinstance(own, Mapping):
                value = {**own, **value}
            merged[key] = value
        return BPSConfig(env_id=self.env_id, **merged)

    # ------------------------------------------------------------------ user envs
    @classmethod
    def from_env(
        cls,
        env: gymnasium.Env,
        *,
        reward_fn: RewardFn | None = None,
        terminal_fn: TerminalFn | None = None,
        boundary_fn: TerminalFn | None = None,
        start_state_fn: StartStateFn | None = None,
        reward_inputs: str | None = None,
        target_state: Any = None,
    ) -> Task:
        """The task of an env object: a thesis task's knowledge where ``env.spec.id`` is one,
        with the user's functions taking precedence; a fresh env comes from ``env.spec``, its
        wrappers included. Where gymnasium cannot recreate one of them, no fresh env is
        built (``rebuildable=False``), rather than one without the user's wrapper."""
        check_env_spaces(env)
        spec = getattr(env, "spec", None)
        env_id = getattr(spec, "id", None)
        base = THESIS_TASKS.get(env_id) if env_id else None
        if base is None:
            name = env_id or type(env.unwrapped).__name__
            base = cls(name)
        factory = None
        lost = [w.name for w in getattr(spec, "additional_wrappers", ()) if w.kwargs is None]
        if spec is not None and not lost:
            factory = _spec_factory(spec)
        changes: dict[str, Any] = {"env_factory": factory, "rebuildable": not lost}
        if spec is not None and spec.kwargs:
            changes["make_kwargs"] = dict(spec.kwargs)
        if reward_fn is not None:
            # the user's reward is the task's reward: no shaping of the env unless it is the
            # thesis task's shaping itself
            changes.update(reward_fn=reward_fn, user_reward=True, shaped=False)
        if terminal_fn is not None:
            changes.update(terminal_fn=terminal_fn, user_terminal=True)
        if boundary_fn is not None:
            changes.update(boundary_fn=boundary_fn, user_boundary=True)
        if start_state_fn is not None:
            changes["start_state_fn"] = start_state_fn
        if reward_inputs is not None:
            changes["reward_inputs"] = reward_inputs
        if target_state is not None:
            changes["target_state"] = target_state
        return dataclasses.replace(base, **changes)


def _spec_factory(spec: gymnasium.envs.registration.EnvSpec) -> Callable[[], gymnasium.Env]:
    def factory() -> gymnasium.Env:
        return gymnasium.make(spec)

    return factory


def _is_shaped(env: gymnasium.Env) -> bool:
    while True:
        if isinstance(env, ShapedRewardWrapper):
            return True
        inner = getattr(env, "env", None)
        if inner is None or inner is env:
            return False
        env = inner


# Thesis chapter 4 settings (DESIGN.md table) as overrides of BPSConfig's defaults, which are
# Pendulum's. PyBullet: thesis 4.2 uses shared-covariance dynamics; D is not stated there, 100
# is our choice (256 on the double pendulum, below).
_BULLET: dict[str, Any] = {
    "horizon": 150,
    "particles": 7,
    "features": 100,
    "shared_covariance": True,
    "reward_features": 100,
    # not in the thesis, whose rollouts never end: imagined particles end where the real
    # episode would (did better in 23 of 24 policy episodes, 3 seeds; issue notes)
    "imagined_termination": True,
    # half the fitness's start states from the policy's real states at step H or later: from
    # reset starts H = 150 of a 1000-step episode cannot see the cart drift into the rail's
    # end after step 150 (docs/findings.md; invertedpendulum_visited_starts at 01db2a6)
    "visited_starts": 0.5,
    # a CMA-ES population of 32 (16 on the classic tasks): reach/stays 8/5 of 10 against 4/2 on
    # InvertedPendulum at the same wall time, 7/6 against 4/1 on the double pendulum at 2.4x;
    # on Pendulum it doubles the time of a run (docs/findings.md; *_popsize_32)
    "cmaes": {"popsize": 32},
}

THESIS_TASKS: dict[str, Task] = {
    task.env_id: task
    for task in (
        Task(
            "Pendulum-v1",
            reward_fn=rewards.pendulum_reward,
            start_state_fn=rewards.pendulum_start_states,
            reward_inputs="sa",
            target_state=(1.0, 0.0, 0.0),
            cost_weights=(1.0, 1.0, 0.0),  # chord distance of the unit pole's tip to upright
            solved_threshold=-200.0,
            # Thesis ambiguity: 4.1 gives Pendulum's torque as a in [-1, 1], yet its lowest
            # reward uses a = 2 and 4.1.3 scales the policy's output to the env's own bounds;
            # we act in the env's [-2, 2], as gymnasium's Pendulum-v0 and -v1 both define it
            settings={
                "horizon": 35,
                # Deviation: the thesis's 30 particles for 60 CMA-ES generations, spent instead
                # on 3x the generations at 10 particles (the same imagined particle-steps), with
                # a replacement in the incumbent check needing 2 standard errors: over seeds
                # 40-69 reach -200 by episode 3 on 17/30 against 9/30, stays through 10 on
                # 11/30 against 9/30; the quickstart 1.13x (docs/findings.md;
                # pendulum_particles_10_generations_180_margin_2_seeds_40_59, _60_69)
                "particles": 10,
                "cmaes": {"generations": 180},
                "incumbent_margin": 2.0,
                # Thesis ambiguity: 4.1.3 says 50 SE features per dynamics output, and also that
                # the dynamics model "remain[s] unchanged" from 4.1.2's, one BLR model of the next
                # state with 256 features. We keep 50 per output: 4.1.2's model (features=256,
                # shared_covariance=True) scored no better on seeds 0-9 and costs more per step
                # (docs/findings.md; pendulum_defaults at cc7ef8c against 7d805d3), and 200
                # per output was no better at 2.6x the time (pendulum_features_200)
                "features": 50,
                "reward_features": 150,
                "incumbent_horizon": "episode",  # its 200 steps: the check sees past H
                # a second search from fresh weights per epoch; InvertedPendulum shares it
                # (below); MountainCar keeps 0: it changed no count at 1.9x the time, and the
                # double pendulum: not measured (docs/findings.md; mountaincar_restarts_1)
                "restarts": 1,
                # a quarter of the particles (8 of 30 when measured, 2 of 10 now) go on where
                # the previous generation's best left its particles, so the fitness sees the
                # steps past H = 35 where the models predict failures: reach by 3 / stays
                # through 10 on 13/10 of 20 seeds against 5/3
                # (docs/findings.md; pendulum_continued_starts*). MountainCar and
                # InvertedPendulum share it (the latter with a check over its episode); the
                # double pendulum keeps 0: on its new seeds 10-15 it reached 9100 by episode
                # 10 on 1 of 6 (the defaults 0 of 4 on 10-13), though on all of 10-13 by
                # episode 12 (inverteddoublependulum_continued_starts_seeds_10_11, _12_15);
                # with the check over its episode 2 of 2 by episode 10, at 1.75x the defaults'
                # time: too few seeds (inverteddoublependulum_continued_check_seeds_10_11);
                # with InvertedPendulum's tolerance as well, 0 of 4 on seeds 12-15
                # (inverteddoublependulum_full_check_seeds_12_15)
                "continued_starts": 0.25,
            },
        ),
        Task(
            "MountainCarContinuous-v0",
            reward_fn=rewards.mountain_car_reward,
            terminal_fn=rewards.mountain_car_terminal,
            start_state_fn=rewards.mountain_car_start_states,
            reward_inputs="sas",
            target_state=(rewards.MOUNTAIN_CAR_GOAL_POSITION, 0.0),
            cost_weights=(1.0, 0.0),
            cost_width=0.3,
            solved_threshold=90.0,
            settings={
                "episodes": 3,
                "horizon": 120,
                "particles": 7,
                "features": 50,
                "reward_features": 50,
                # particles end at the goal and are paid a learned terminal bonus, optimistic
                # at the declared reward size until the goal is seen: in place of the seed
                # code's hand-set reward prior, whose fit extrapolated 170-2200 per step past
                # the goal (docs/findings.md; experiments mountaincar_defaults at 7d805d3,
                # mountaincar_terminal_reward, mountaincar_hand_set_prior)
                "imagined_termination": True,
                "terminal_reward_scale": 100.0,
                # Pendulum's continued particles (2 of 7): a search whose policies reach the
                # goal only after H = 120 steps sees it: 20/20 seeds reach 90 by episode 2
                # against 18/20 without (seeds 0 and 19 did nothing through 8 and 6 episodes;
                # docs/findings.md; mountaincar_continued_starts*, *_no_continued_starts*)
                "continued_starts": 0.25,
            },
        ),
        # The env pays +1 per step; cos(pole angle) is the thesis's shaping (4.2).
        Task(
            "InvertedPendulumBulletEnv-v0",
            reward_fn=rewards.cos_pole_angle_reward,
            terminal_fn=rewards.inverted_pendulum_terminal,
            boundary_fn=rewards.bullet_rail_end,
            start_state_fn=rewards.inverted_pendulum_start_states,
            reward_inputs="sas",
            shaped=True,
            target_state=(0.0, 0.0, 1.0, 0.0, 0.0),
            cost_weights=(1.0, 0.0, 1.0, 1.0, 0.0),
            solved_threshold=950.0,
            # a candidate must beat the incumbent by 0.1% of its imagined return: once solved,
            # both sit at the maximum and tiny wins replaced working policies (evaluations
            # below 950 after the first reach: 12 of 77 against 25 of 77, seeds 0-15; stays
            # 8 of 16 against 5). The double pendulum keeps 0: not measured there
            # (docs/findings.md; invertedpendulum_tolerance, _tolerance_seeds_10_15).
            # Pendulum's continued particles (2 of 7), and the incumbent check over the
            # episode ("episode": its 1000 steps), as Pendulum's over its 200: with the
            # 150-step check the two policies tie at the maximum whatever happens after step
            # 150. Together: stays through 8 on 13/20 seeds against 10/20, evaluations below
            # 950 after the first reach 2 of 98 against 12 of 94; reach by 3 on 14/20 against
            # 13/20
            # (invertedpendulum_continued_check_1000 against today's defaults before it and
            # invertedpendulum_continued_starts, whose 150-step check gave 13/20 and 9/20);
            # the check alone changed no count (invertedpendulum_check_1000_seeds_10_19).
            # Pendulum's second search per epoch from fresh weights, judged over the episode:
            # reach by 3 on 18/20 seeds against 14/20, stays 16/20 against 13/20, at 2x the
            # wall time (invertedpendulum_continued_check_restarts_1*, seeds 0-19; with the
            # 150-step check it lost every stay: invertedpendulum_restarts_1). On new seeds
            # 20-29 these defaults gave 7/10 and 6/10 (invertedpendulum_defaults_seeds_20_29).
            # Each imagined step drawn from the epistemic part of the predictive only, as on
            # the double pendulum: reach by 3 on 13/18 new seeds 30-47 (the predictive's 13/18)
            # and at 950 at episode 2 on 8 against 4; over 8 episodes on seeds 20-29 reach by
            # 3 on 9/10 and stays through 8 on 8/10, against 7/10 and 6/10, the rule set
            # before its rows (invertedpendulum_epistemic_reach_probe_seeds_30_47,
            # invertedpendulum_epistemic_seeds_20_29; docs/findings.md). On new seeds 30-39:
            # 6/10 and 3/10 (invertedpendulum_defaults_seeds_30_39), short of the target.
            # Thesis deviation: one dynamics model per state output, as on the classic tasks,
            # not 4.2's multi-output model, which the thesis chose for speed. On seeds 30-39
            # reach by 3 on 7/10 and stays through 8 on 5/10 against 6/10 and 3/10, at about
            # 2.8x the wall time, the rule set before its rows; the 3-episode probe on 30-47
            # reached by 3 on 15/18 against 13/18 (invertedpendulum_per_output_seeds_30_39,
            # invertedpendulum_per_output_reach_probe_seeds_30_47; docs/findings.md). The
            # double pendulum keeps the multi-output model: not measured there (9 outputs of
            # 256 features each would cost far more)
            settings=_BULLET
            | {
                "incumbent_tolerance": 0.001,
                "continued_starts": 0.25,
                "incumbent_horizon": "episode",
                "restarts": 1,
                "imagined_noise": "epistemic",
                "shared_covariance": False,
            },
        ),
        # The reward is a function of the pre-step state only (see envs/rewards.py).
        Task(
            "InvertedDoublePendulumBulletEnv-v0",
            reward_fn=rewards.inverted_double_pendulum_reward,
            terminal_fn=rewards.inverted_double_pendulum_terminal,
            boundary_fn=rewards.bullet_rail_end,
            start_state_fn=rewards.inverted_double_pendulum_start_states,
            reward_inputs="sa",
            target_state=(0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 1.0, 0.0, 0.0),
            cost_weights=(1.0, 0.0, 1.0, 1.0, 1.0, 0.0, 1.0, 1.0, 0.0),
            solved_threshold=9100.0,
            # 256 dynamics features, the seed code's D, for its 10 inputs (InvertedPendulum's 6
            # keep 100): final evaluation >= 9100 on 6 of 10 seeds against 3, reach by 10 on 4
            # against 2, at 2x the time; on InvertedPendulum 256 held on 0 of 4 seeds against
            # 3 (docs/findings.md; inverteddoublependulum_features_256,
            # invertedpendulum_features_256).
            # Each imagined step drawn from the epistemic part of the predictive only
            # (imagined_noise), so that particles last as long as real episodes do, and a
            # fitness horizon that grows with the longest real policy episode, clipped to
            # [150, 250] (horizon_max), so the search sees the drift to the rail once an
            # episode lasts past 150: on new seeds 12-19 reach 9100 by episode 10 on 5 / 8
            # (the rule set before the rows), 8 / 12 with seeds 20-23, and stays through 12 on
            # 6 / 12, against 0 / 2 on 12-13 at the settings before it and 1 / 4 on 12-15 with
            # the epistemic part alone (docs/findings.md; inverteddoublependulum_defaults_seeds_
            # 20_23, _epistemic_horizon_growth_seeds_12_15, _16_19, _epistemic_noise_seeds_12_15,
            # _defaults_seeds_10_13). InvertedPendulum draws the same way (above)
            settings=_BULLET | {"features": 256, "imagined_noise": "epistemic", "horizon_max": 250},
        ),
        # Not a thesis task; its true reward is the same cos(pole angle).
        Task(
            "InvertedPendulumSwingupBulletEnv-v0",
            reward_fn=rewards.cos_pole_angle_reward,
            start_state_fn=rewards.inverted_pendulum_swingup_start_states,
            reward_inputs="sas",
            target_state=(0.0, 0.0, 1.0, 0.0, 0.0),
            cost_weights=(1.0, 0.0, 1.0, 1.0, 0.0),
            settings=_BULLET | {"imagined_termination": False},
        ),
    )
}


def get_task(env_id: str, **make_kwargs: Any) -> Task:
    """The task of a gymnasium id: a thesis task where it is one, else a bare task (nothing
    known beyond the spaces). ``make_kwargs`` go to ``gymnasium.make``; the known functions of
    a thesis task describe the env with its default arguments, so kwargs that change its
    reward or termination (MountainCar's ``goal_velocity``) are refused.
    Raises ValueError for an unknown id (with close matches)."""
    name = resolve_id(env_id)
    if name == "MountainCarContinuous-v0" and "goal_velocity" in make_kwargs:
        raise ValueError(
            "get_task: goal_velocity changes MountainCar's termination and reward, which the "
            "task's torch functions do not follow; build the env yourself and use "
            "Task.from_env(env, reward_fn=..., terminal_fn=...)"
        )
    base = THESIS_TASKS.get(name) or Task(name)
    return dataclasses.replace(base, make_kwargs=dict(make_kwargs)) if make_kwargs else base


def episode_decisions(config: BPSConfig, time_limit: int | None) -> int | None:
    """The agent's decisions per real episode where known: the smaller of the env's time
    limit (``time_limit``, env steps, e.g. ``env.spec.max_episode_steps``) and
    ``config.max_episode_steps``, over ``config.action_repeat``; None: neither is known."""
    known = [int(n) for n in (time_limit, config.max_episode_steps) if n is not None]
    return min(known) // config.action_repeat if known else None


def resolve_episode_horizon(config: BPSConfig, time_limit: int | None) -> BPSConfig:
    """``config`` with ``incumbent_horizon="episode"`` made the episode's decisions
    (:func:`episode_decisions`); unchanged otherwise. An episode of unknown length is an
    error."""
    if config.incumbent_horizon != "episode":
        return config
    steps = episode_decisions(config, time_limit)
    if steps is None:
        raise ValueError(
            "incumbent_horizon='episode' needs the episode's length, and the env has no time "
            "limit: set max_episode_steps, or incumbent_horizon to a number of steps"
        )
    return config.replace(incumbent_horizon=steps)


def time_limit_of(env: Any) -> int | None:
    """The env's own time limit in env steps: ``env.spec.max_episode_steps``, else that of a
    ``gymnasium.wrappers.TimeLimit`` among its wrappers (an env built without a spec); None:
    none."""
    limit = getattr(getattr(env, "spec", None), "max_episode_steps", None)
    while limit is None and isinstance(env, gymnasium.Wrapper):
        if isinstance(env, gymnasium.wrappers.TimeLimit):
            limit = env._max_episode_steps
        env = env.env
    return None if limit is None else int(limit)


def thesis_config(env_id: str, **overrides: Any) -> BPSConfig:
    """The thesis settings for ``env_id`` (BPSConfig's defaults for another registered id),
    with ``overrides`` (fields of :class:`BPSConfig`). An id gymnasium does not know is an
    error with close matches; for a user's unregistered env use ``BPSConfig(...)``."""
    return get_task(env_id).config(**overrides)


def resolve_task(env: Any, user: dict[str, Any]) -> tuple[Task, gymnasium.Env]:
    """The task of an agent's ``env`` argument (an id, a Task or an env object) with the
    user's functions (``reward_fn``, ``terminal_fn``, ``boundary_fn``, ``start_state_fn``;
    None: not given), and the (shaped) env the agent runs on."""
    given = {k: v for k, v in user.items() if v is not None}
    if isinstance(env, (str, Task)):
        task = get_task(env) if isinstance(env, str) else env
        if given:
            flags = {
                "reward_fn": "user_reward",
                "terminal_fn": "user_terminal",
                "boundary_fn": "user_boundary",
            }
            extra = {flags[k]: True for k in given if k in flags}
            task = dataclasses.replace(
                task, **given, **extra, shaped=task.shaped and "reward_fn" not in given
            )
        return task, task.make_env()
    if not isinstance(env, gymnasium.Env):
        raise ValueError(
            f"env must be a gymnasium id, a Task or a gymnasium.Env, received {type(env).__name__}"
        )
    task = Task.from_env(env, **given)
    return task, task.wrap(env)


def resolve_config(config: BPSConfig | None, task: Task) -> BPSConfig:
    """``config`` (default: the task's thesis settings) with "auto" choices made for ``task``;
    a conflict between the config and what the user gave is an error."""
    if config is None:
        config = task.config()
    if not isinstance(config, BPSConfig):
        raise ValueError(f"config must be a BPSConfig, received {type(config).__name__}")
    if config.env_id is not None and config.env_id != task.env_id:
        raise ValueError(
            f"config is for {config.env_id!r} but the env is {task.env_id!r}: use "
            f"thesis_config({task.env_id!r}) or config.replace(env_id={task.env_id!r})"
        )
    reward = config.reward
    if reward == "auto":
        reward = "known" if task.user_reward else "learned"
    elif reward == "learned" and task.user_reward:
        raise ValueError(
            "reward_fn was given but config.reward='learned': drop reward_fn or set reward='known'"
        )
    if reward == "known" and config.action_repeat > 1:
        raise ValueError(
            f"config.action_repeat={config.action_repeat} needs the learned reward: a known "
            f"reward_fn scores one env step, not {config.action_repeat} held ones; use "
            f"reward='learned' or action_repeat=1"
        )
    if reward == "known" and task.reward_fn is None:
        raise ValueError(
            f"config.reward='known' but no reward function is known for {task.env_id!r}: "
            f"pass reward_fn=(s, a, s_next) -> r, or use reward='learned'"
        )
    term = config.imagined_termination
    if term is None:
        term = task.user_terminal
    elif not term and task.user_terminal:
        raise ValueError(
            "terminal_fn was given but config.imagined_termination=False: drop terminal_fn "
            "or set it True"
        )
    if term and task.terminal_fn is None:
        raise ValueError(
            f"config.imagined_termination=True but no termination function is known for "
            f"{task.env_id!r}: pass terminal_fn=(s, a, s_next) -> bool"
        )
    if config.terminal_reward_scale is not None and (reward != "learned" or not term):
        raise ValueError(
            "terminal_reward_scale is a prior of the learned reward at imagined terminations: "
            "it needs reward='learned' and imagined_termination=True (or drop it)"
        )
    # settings of the learned reward model that a known reward would silently leave unused
    for name, given in (
        ("reward_linear_features", config.reward_linear_features),
        ("reward_prior", config.reward_prior is not None),
        ("reward_prior_mean", config.reward_prior_mean != "data"),
    ):
        if given and reward != "learned":
            raise ValueError(
                f"{name} is a setting of the learned reward model, and the reward here is "
                f"known: drop {name} or set reward='learned'"
            )
    if config.reward_optimism > 0 and reward != "learned":
        raise ValueError(
            f"reward_optimism={config.reward_optimism} is a bonus on the learned reward's "
            "uncertainty, and the reward here is known: set reward_optimism=0 or "
            "reward='learned'"
        )
    boundary = config.imagined_boundary
    if boundary is None:
        boundary = task.boundary_fn is not None
    elif not boundary and task.user_boundary:
        raise ValueError(
            "boundary_fn was given but config.imagined_boundary=False: drop boundary_fn or "
            "set it True"
        )
    elif boundary and task.boundary_fn is None:
        raise ValueError(
            f"config.imagined_boundary=True but no boundary function is known for "
            f"{task.env_id!r}: give the Task a boundary_fn=(s, a, s_next) -> bool, or drop it"
        )
    inputs = task.reward_inputs if config.reward_inputs == "task" else config.reward_inputs
    return config.replace(
        env_id=task.env_id, reward=reward, imagined_termination=term,
        imagined_boundary=boundary, reward_inputs=inputs,
    )  # fmt: skip


def check_task_functions(task: Task, state_dim: int, action_dim: int) -> None:
    """Call the task's functions once on a small batch and check what they return (shape,
    dtype, finiteness): a one-line ValueError naming the function, before any work."""
    import torch

    gen = torch.Generator().manual_seed(0)
    s = 0.1 * torch.randn(2, state_dim, generator=gen, dtype=torch.float64)
    a = 0.1 * torch.randn(2, action_dim, generator=gen, dtype=torch.float64)
    s2 = s + 0.01
    for name in ("reward_fn", "terminal_fn", "boundary_fn"):
        fn = getattr(task, name)
        if fn is None:
            continue
        try:
            out = torch.as_tensor(fn(s, a, s2))
        except Exception as exc:
            raise ValueError(
                f"{name}(s (2, {state_dim}), a (2, {action_dim}), s_next (2, {state_dim})) "
                f"failed: {type(exc).__name__}: {exc}"
            ) from None
        if out.shape != (2,):
            raise ValueError(
                f"{name} must return shape (...,) for inputs (..., S): for a batch of 2 it "
                f"returned shape {tuple(out.shape)}"
            )
        if name == "reward_fn" and not torch.isfinite(out.to(torch.float64)).all():
            raise ValueError(f"reward_fn returned non-finite rewards {out.tolist()}")
    if task.start_state_fn is not None:
        out = torch.as_tensor(task.start_state_fn(3, torch.Generator().manual_seed(0)))
        if out.shape != (3, state_dim) or not torch.isfinite(out).all():
            raise ValueError(
                f"start_state_fn(3, generator) must return finite (3, {state_dim}) states, "
                f"returned shape {tuple(out.shape)}"
            )
