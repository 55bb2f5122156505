"""Frozen configs with the thesis settings per environment (thesis chapter 4, DESIGN.md)."""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from typing import Any

from bayes_policy_search.optim.cmaes import CMAESConfig


@dataclass(frozen=True)
class RewardPrior:
    """Hand-set hyperparameters for the learned reward model (no LML fit), in raw units, until
    the data reject them (``BPSConfig.reward_prior_check``).

    Used where the LML fit is known to mislead: fitted on data that never saw the goal, the
    reward model is confident the goal pays nothing (MountainCar, DESIGN.md "Belief tracking").
    """

    lengthscale: float = 1.0
    """length-scale of the SE kernel on standardised inputs"""
    signal_std: float = 2.3
    """signal amplitude sf"""
    noise_std: float = 1.0
    """observation noise std, raw reward units"""
    prior_std: float = 500.0
    """prior std tau of the weights, raw reward units (prior function std ~ tau * sf)"""


@dataclass(frozen=True)
class BPSConfig:
    """Settings of Bayesian policy search (thesis Algorithm 2)."""

    env_id: str = "Pendulum-v1"
    """gymnasium id of the task"""
    episodes: int = 4
    """real episodes in total, the random ones included"""
    random_episodes: int = 1
    """episodes with uniformly random actions before the first fit (Algorithm 2, line 1)"""
    max_episode_steps: int | None = None
    """cap on the steps of a real episode (None: the env's own limit)"""
    horizon: int = 35
    """H, imagined steps per rollout"""
    particles: int = 30
    """P, Monte Carlo particles per candidate"""
    gamma: float = 0.995
    """discount of the imagined return"""
    imagined_termination: bool = False
    """end imagined particles where the env's known termination function (EnvSpec.terminal_fn,
    e.g. MountainCar's goal) says the real episode would end; the thesis's rollouts never end
    (4.2), so a particle at MountainCar's goal keeps collecting the learned +100"""
    visited_starts: float = 0.0
    """fraction of the P start states of the imagined rollouts drawn from the states visited by
    the policy's real episodes so far (random episodes excluded) instead of the reset
    distribution. Algorithm 2 (line 2) draws them all from
    the reset distribution; eq. 3.2 writes the objective as V(s_t, x_t) from any state s_t of an
    episode. With H = 35 on a 200-step Pendulum episode, reset starts optimise only the first 35
    steps, and a policy can fail after them from starts where the model predicts that failure
    (results/diagnose_pendulum_seed1.md); visited starts put those later states in the fitness"""
    features: int = 50
    """D, random features per dynamics output"""
    shared_covariance: bool = False
    """one multi-output dynamics model instead of one per output (thesis: pybullet tasks)"""
    delta_targets: bool = True
    """model s' - s instead of s' (the thesis's text and seed code use s'; deltas fit better)"""
    kernel: str = "se"
    """kernel of the random features: se, matern12, matern32, matern52"""
    fit_iterations: int = 100
    """L-BFGS iterations of the hyperparameter fit per model and epoch"""
    noise_std_floor: float = 1e-2
    """lower bound of fitted noise std (standardised units). On Pendulum's deterministic
    dynamics the fit drives the noise to any floor; at 1e-3 the fitted posterior is so
    ill-conditioned that imagined states leave the data and the policy fails (eval -666 vs
    -164 at 1e-2 after 2 episodes, seed 0)"""
    max_lengthscale: float | None = 100.0
    """soft upper bound of fitted length-scales, in input stds (BLRRegressor.
    hyperparameter_penalty; None: LML alone, as the thesis)"""
    max_snr: float | None = 500.0
    """soft upper bound of the fitted signal-to-noise ratio (same penalty; None: no bound).
    Without the two bounds the Pendulum reward fit of seed 6 ran off to sf = 3e5 and the policy
    chased +2700 per step the model promised where the true reward is -13"""
    reward: str = "learned"
    """learned: a BLR reward model; known: the env's torch reward function"""
    reward_features: int = 150
    """D of the learned reward model"""
    reward_inputs: str = "sa"
    """inputs of the learned reward model: sa = [s, a] (thesis), sas = [s, a, s']"""
    sample_reward: bool = True
    """sample imagined rewards from the reward predictive (seed code) instead of its mean"""
    reward_prior: RewardPrior | None = None
    """hand-set reward hyperparameters (None: fit them by LML)"""
    reward_prior_check: float | None = 5.0
    """with a ``reward_prior``: once an observed reward lies more than this many predictive
    standard deviations from the hand-set model fitted on all data, the data have rejected the
    prior, and from then on the reward hyperparameters are fitted by LML (None: keep the
    hand-set ones, as the thesis's seed code). Not in the thesis. On MountainCar, seeds 0-19:
    reach 16 / 20 and stays 11 / 20, against 13 / 20 and 6 / 20 without it (README, Results)"""
    belief_tracking: bool = True
    """update each particle's posterior at every imagined step (thesis eq. 3.3)"""
    belief_input: bool = True
    """feed the belief embedding to the policy"""
    belief_dim: int | None = None
    """K, belief embedding size (None: the state dim, as the thesis code)"""
    hidden: tuple[int, ...] = (8,)
    """tanh hidden layer sizes of the policy"""
    cmaes: CMAESConfig = field(default_factory=CMAESConfig)
    """CMA-ES settings (sigma0, popsize, generations per epoch, report)"""
    rollout_dtype: str = "float64"
    """dtype of the belief histories in imagined rollouts (the memory-bound part); features,
    means, variances, states and returns are float64 either way, and fits are always float64.
    float32 makes a Pendulum generation a little faster (BENCHMARKS.md: 136 against 144 ms with
    the fused kernels, 154 against 186 ms with torch ops) and falls back to float64 where it is
    not trusted (belief.FLOAT32_MAX_PRIOR_QUAD), but in our runs it changed learning by more than
    seed noise on MountainCar (README, Results), so float64 is the default"""
    keep_incumbent: bool = True
    """after CMA-ES, re-evaluate its choice and the previous epoch's policy on fresh common
    random numbers (``eval_particles`` particles, ``incumbent_horizon`` steps) under the newly
    fitted models and keep the better one; from the second policy search on (the first has
    only the random initial policy to compare with). Not in the thesis: Algorithm 2 always
    takes the new policy, and a restart at sigma0 = 2 can end an epoch worse than it began
    (MountainCar fell from 93 to -100 after solving). Measured effects in README, Results"""
    incumbent_margin: float = 0.0
    """with ``keep_incumbent``: the candidate replaces the incumbent only if its imagined return
    beats the incumbent's by more than this many standard errors of the difference (the
    particle-wise differences: both run on the same starts and noise). 0: the higher return
    wins. Not in the thesis; a guard against replacing a policy on Monte Carlo noise"""
    incumbent_horizon: int | None = None
    """imagined steps of the incumbent check (None: ``horizon``). Longer than H, it judges the
    two policies on more of the episode than the fitness sees (Pendulum: 200, its episode)"""
    restarts: int = 0
    """extra CMA-ES searches per epoch, each from fresh N(0, 1) weights (CMAESTrainer.
    random_start), besides the one warm-started from the previous policy; the searches'
    results (and the incumbent, with ``keep_incumbent``) are then judged like the incumbent
    check and the best is kept. Not in the thesis (one warm-started search per epoch). Each
    costs a full ``cmaes.generations`` budget. Why: one search can settle in a basin whose
    policies all fail after the H imagined steps (results/oneoff/
    pendulum_snapshot_selection.py), and a warm start keeps it there"""
    eval_episodes: int = 10
    """evaluation episodes after every real episode (fixed seeds)"""
    eval_particles: int = 100
    """particles for the logged imagined return of the chosen policy"""

    def __post_init__(self) -> None:
        checks = [
            ("episodes", self.episodes, 1),
            ("random_episodes", self.random_episodes, 1),
            ("horizon", self.horizon, 1),
            ("particles", self.particles, 1),
            ("features", self.features, 1),
            ("reward_features", self.reward_features, 1),
            ("fit_iterations", self.fit_iterations, 0),
            ("eval_episodes", self.eval_episodes, 0),
            ("eval_particles", self.eval_particles, 1),
        ]
        for name, value, low in checks:
            if not isinstance(value, int) or value < low:
                raise ValueError(f"{name} must be an integer >= {low}, received {value!r}")
        if self.random_episodes > self.episodes:
            raise ValueError(
                f"random_episodes ({self.random_episodes}) cannot exceed episodes ({self.episodes})"
            )
        if self.max_episode_steps is not None and self.max_episode_steps < 1:
            raise ValueError(f"max_episode_steps must be >= 1, received {self.max_episode_steps}")
        if not 0.0 <= self.visited_starts <= 1.0:
            raise ValueError(f"visited_starts must be in [0, 1], received {self.visited_starts}")
        if not 0.0 < self.gamma <= 1.0:
            raise ValueError(f"gamma must be in (0, 1], received {self.gamma}")
        if self.reward not in ("learned", "known"):
            raise ValueError(f"reward must be 'learned' or 'known', received {self.reward!r}")
        if self.reward_inputs not in ("sa", "sas"):
            raise ValueError(
                f"reward_inputs must be 'sa' or 'sas', received {self.reward_inputs!r}"
            )
        if self.rollout_dtype not in ("float32", "float64"):
            raise ValueError(
                f"rollout_dtype must be 'float32' or 'float64', received {self.rollout_dtype!r}"
            )
        if not (
            isinstance(self.incumbent_margin, (int, float))
            and self.incumbent_margin >= 0
            and math.isfinite(self.incumbent_margin)
        ):
            raise ValueError(
                f"incumbent_margin must be a finite number >= 0 (standard errors), received "
                f"{self.incumbent_margin!r}"
            )
        if self.incumbent_horizon is not None and (
            not isinstance(self.incumbent_horizon, int) or self.incumbent_horizon < 1
        ):
            raise ValueError(
                f"incumbent_horizon must be an integer >= 1 or None, "
                f"received {self.incumbent_horizon!r}"
            )
        if not isinstance(self.restarts, int) or self.restarts < 0:
            raise ValueError(f"restarts must be an integer >= 0, received {self.restarts!r}")
        if self.reward_prior_check is not None and not (
            isinstance(self.reward_prior_check, (int, float))
            and not isinstance(self.reward_prior_check, bool)
            and math.isfinite(self.reward_prior_check)
            and self.reward_prior_check > 0
        ):
            raise ValueError(
                f"reward_prior_check must be a finite number > 0 (predictive standard "
                f"deviations) or None, received {self.reward_prior_check!r}"
            )
        for name, v in (("max_lengthscale", self.max_lengthscale), ("max_snr", self.max_snr)):
            if v is not None and not (isinstance(v, (int, float)) and math.isfinite(v) and v > 1):
                raise ValueError(f"{name} must be a finite number > 1 or None, received {v!r}")
        if self.belief_dim is not None and self.belief_dim < 1:
            raise ValueError(f"belief_dim must be >= 1 or None, received {self.belief_dim}")
        if not self.hidden or any(h < 1 for h in self.hidden):
            raise ValueError(
                f"hidden must be non-empty positive layer sizes, received {self.hidden}"
            )

    def replace(self, **changes: Any) -> BPSConfig:
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> BPSConfig:
        d = dict(d)
        unknown = set(d) - {f.name for f in dataclasses.fields(cls)}
        if unknown:
            raise ValueError(f"unknown config fields {sorted(unknown)}")
        if isinstance(d.get("cmaes"), dict):
            d["cmaes"] = CMAESConfig(**d["cmaes"])
        if isinstance(d.get("reward_prior"), dict):
            d["reward_prior"] = RewardPrior(**d["reward_prior"])
        if "hidden" in d:
            d["hidden"] = tuple(d["hidden"])
        return cls(**d)


# Thesis chapter 4 settings (DESIGN.md table). MountainCar's reward model uses the seed code's
# hand-set hyperparameters: a reward model fitted by LML on do-nothing data is confident that
# the unexplored goal pays nothing, and the search stays at doing nothing (DESIGN.md).
_BULLET: dict[str, Any] = {
    "horizon": 150,
    "particles": 7,
    "features": 100,
    "shared_covariance": True,
    "reward_features": 100,
}
THESIS_CONFIGS: dict[str, BPSConfig] = {
    "Pendulum-v1": BPSConfig(
        env_id="Pendulum-v1",
        horizon=35,
        particles=30,
        features=50,
        reward_features=150,
        incumbent_horizon=200,  # the episode length: the check sees past the 35 steps
        # one restart per epoch: 10 seeds reach -200 within 4 episodes in 9 (6 without) and
        # stay there in 8 (5 without); README, Results
        restarts=1,
    ),
    "MountainCarContinuous-v0": BPSConfig(
        env_id="MountainCarContinuous-v0",
        episodes=3,
        horizon=120,
        particles=7,
        features=50,
        reward_features=50,
        reward_inputs="sas",
        reward_prior=RewardPrior(),
    ),
    # thesis 4.2: shared-covariance dynamics; D is not stated there, 100 is our choice. Both
    # have had a first learning check (3 seeds x 5 episodes, README).
    # Imagined particles end where the real episode would (|theta| > 0.2): not in the thesis,
    # whose rollouts never end; with it all 3 seeds we ran did better at every episode
    # (README, Results). The shaped reward (thesis 4.2) stays.
    "InvertedPendulumBulletEnv-v0": BPSConfig(
        env_id="InvertedPendulumBulletEnv-v0",
        reward_inputs="sas",
        imagined_termination=True,
        **_BULLET,
    ),
    # the same termination default: 11 of its 12 policy episodes (3 seeds) did better with it
    "InvertedDoublePendulumBulletEnv-v0": BPSConfig(
        env_id="InvertedDoublePendulumBulletEnv-v0",
        reward_inputs="sa",
        imagined_termination=True,
        **_BULLET,
    ),
}


def thesis_config(env_id: str, **overrides: Any) -> BPSConfig:
    """The thesis settings for ``env_id`` (defaults for other ids), with ``overrides``."""
    base = THESIS_CONFIGS.get(env_id, BPSConfig(env_id=env_id))
    return base.replace(**overrides) if overrides else base
