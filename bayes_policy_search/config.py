"""Frozen configs of Bayesian policy search; the thesis settings per task are in tasks.py."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from typing import Any, Literal

from bayes_policy_search.optim.cmaes import CMAESConfig
from bayes_policy_search.validation import check_fields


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

    def __post_init__(self) -> None:
        check_fields(self)
        for f in dataclasses.fields(self):
            if getattr(self, f.name) <= 0:
                raise ValueError(
                    f"reward_prior.{f.name} must be > 0, received {getattr(self, f.name)}"
                )


@dataclass(frozen=True)
class BPSConfig:
    """Settings of Bayesian policy search (thesis Algorithm 2)."""

    env_id: str | None = None
    """gymnasium id of the task the config is for (None: any); an agent on another env refuses
    it"""
    episodes: int = 4
    """real episodes in total, the random ones included"""
    random_episodes: int = 1
    """episodes with uniformly random actions before the first fit (Algorithm 2, line 1)"""
    random_action_hold: int = 1
    """steps each uniformly random action of those episodes is held for (1: a fresh draw every
    step, the thesis); held actions push the system further from its reset states"""
    action_repeat: int = 1
    """env steps each action of the agent is held for, in real and evaluation episodes (1:
    every step, the thesis). The models then learn the k-step transition and its summed
    reward, an imagined step (``horizon``) is k env steps, and ``random_action_hold`` counts
    held actions. Needs the learned reward: a known reward is a function of one env step.
    An episode that ends inside a held action ends with a shorter transition: the dynamics
    fit and the step reward model leave it out (``WorldModel.full_steps``). Approximation, not
    corrected: imagined termination and the rail boundary are checked once per held action,
    not at each env step"""
    max_episode_steps: int | None = None
    """cap on the env steps of a real episode (None: the env's own limit); a multiple of
    ``action_repeat``"""
    horizon: int = 35
    """H, imagined steps per rollout (each ``action_repeat`` env steps); with ``horizon_max``
    set (the double pendulum's default: 250), the shortest, which the horizon grows from"""
    horizon_max: int | None = None
    """None: every epoch's fitness horizon is ``horizon``. A number: each epoch's horizon is
    the longest real policy episode so far (decisions; random episodes excluded), clipped to
    [``horizon``, ``horizon_max``], so that imagined steps past H are spent only once the
    policy has lived that long where the models can follow it (``WorldModel.horizon``). The
    incumbent check (with ``incumbent_horizon`` None) and the visited starts follow it. Not in
    the thesis, whose H is fixed (docs/findings.md, double pendulum)"""
    particles: int = 30
    """P, Monte Carlo particles per candidate"""
    gamma: float = 0.995
    """discount of the imagined return"""
    imagined_noise: Literal["predictive", "epistemic"] = "predictive"
    """what each imagined step draws its next state (and, with ``sample_reward``, its reward)
    from: ``predictive``, the models' predictive ``noise_var (1 + phi^T A^-1 phi)`` (thesis
    3.1, 3.3); ``epistemic``, its epistemic part ``noise_var phi^T A^-1 phi`` only, the
    uncertainty about the mean. Not in the thesis. Why: on a deterministic simulator the
    fitted noise is the features' misfit, not randomness of the env, and a fresh draw of it at
    every imagined step is a random walk the real system does not have: on the double
    pendulum it ends the imagined particles of a policy that holds 160-325 real steps at a
    median of about 110 (docs/findings.md). Each particle's posterior still observes its draw
    under the fitted noise (eq. 3.3 unchanged). Pendulum keeps the predictive: with the
    epistemic part it reached -200 by episode 3 on 7 of 20 seeds against 10
    (pendulum_epistemic_reach_probe_seeds_20_39)"""
    imagined_termination: bool | None = None
    """end imagined particles where the task's termination function (Task.terminal_fn, e.g.
    MountainCar's goal) says the real episode would end; the thesis's rollouts never end (4.2).
    None: on exactly when the user gave a terminal_fn (or the task's settings say so)"""
    imagined_boundary: bool | None = None
    """end imagined particles at the task's hard limits (Task.boundary_fn: the PyBullet carts'
    rail ends, |x| >= 1), which the smooth model cannot learn, and leave the real transitions
    that reach them out of the dynamics fit; not in the thesis, whose rollouts never end.
    None: on exactly where the task has a boundary_fn"""
    visited_starts: float = 0.0
    """fraction of the P start states of the imagined rollouts drawn from the states visited by
    the policy's real episodes so far (random episodes excluded) at step H or later, instead of
    the reset distribution (all reset draws until a policy episode lasts past H). Algorithm 2
    (line 2) draws them all from the reset distribution; eq. 3.2 writes the objective as
    V(s_t, x_t) from any state s_t of an episode. With H = 35 on a 200-step Pendulum episode,
    reset starts optimise only the first 35 steps, and a policy can fail after them from starts
    where the model predicts that failure (docs/findings.md); visited starts put those later
    states in the fitness. States before step H are left out: reset starts already cover them,
    and those of a short failing episode are mostly unrecoverable ones"""
    continued_starts: float = 0.0
    """fraction of the P particles of each CMA-ES generation that continue the search's own
    imagined episodes: they start where the previous generation's best candidate left its
    particles after H steps, so generation after generation they score steps H..2H, 2H..3H,
    ... up to the real episode's length (continued_starts.py). The others are drawn as
    before. Not in the thesis, whose fitness sees H steps from reset states only: an H-step
    fitness cannot see a failure after step H that the models predict, and a longer horizon
    costs rollout steps; these cost none (the engine returns every candidate's end states). Needs
    ``fitness_draws = "generation"``"""
    continued_weights: Literal["equal", "discount"] = "equal"
    """with ``continued_starts``: how a continued particle's H-step return counts in the
    fitness. "equal": as a fresh particle's. "discount": weighted by gamma**t, t the imagined
    steps behind its start, as steps t..t+H count in the episode's discounted return (the
    fitness is then the weighted mean over particles; its ranking of a generation is that of
    the weighted sum). Not in the thesis. Why: with equal weights a particle 750 imagined steps
    into an episode of the early models counts as much as the first H steps from a reset.
    Measured no lever on InvertedPendulum or Pendulum, so off on every task (docs/findings.md;
    invertedpendulum_continued_discount, pendulum_continued_discount_seeds_20_39)"""
    features: int = 50
    """D, random features per dynamics output"""
    shared_covariance: bool = False
    """one multi-output dynamics model instead of one per output (thesis: pybullet tasks)"""
    delta_targets: bool = True
    """model s' - s instead of s' (the thesis's text and seed code use s'; deltas fit better)"""
    kernel: Literal["se", "matern12", "matern32", "matern52"] = "se"
    """kernel of the random features: se, matern12, matern32, matern52"""
    linear_features: bool = False
    """the dynamics models' kernel is SE + linear: the standardised inputs are appended to the
    random features, with a fitted amplitude (models/regressor.py). Not in the thesis (SE
    alone); off the data an SE model returns to its prior mean, a linear part carries the
    data's trend on"""
    reward_linear_features: bool = False
    """the same for the learned reward model (LML-fitted; not with a hand-set reward_prior)"""
    feature_sampling: Literal["iid", "qmc"] = "iid"
    """how the random features' frequencies and phases are drawn, for the dynamics and the
    learned reward: iid (thesis) or qmc, a scrambled Sobol sequence (models/features.py),
    which approximates the kernel more closely at the same D"""
    feature_draws: int = 1
    """E, draws of the random features of the dynamics and learned reward models, each fitted
    on the same data with the hyperparameters fitted on the first; the particles of every
    imagined rollout are dealt round-robin over them (bayes_policy_search/ensemble.py). 1: one
    draw (the thesis). Not in the thesis; against random features' confidence off the data.
    Needs particles and eval_particles >= E"""
    fit_iterations: int = 100
    """L-BFGS iterations of the hyperparameter fit per model and epoch"""
    noise_std_floor: float = 1e-2
    """lower bound of fitted noise std (standardised units). On Pendulum's deterministic
    dynamics the fit drives the noise to any floor, and a tiny floor leaves the posterior so
    ill-conditioned that imagined states leave the data"""
    max_lengthscale: float | None = 100.0
    """soft upper bound of the dynamics models' fitted length-scales, in input stds
    (BLRRegressor.hyperparameter_penalty; None: LML alone, as the thesis)"""
    reward_max_lengthscale: float | None = 100.0
    """the same soft bound for the learned reward model's length-scales (None: none);
    docs/findings.md has what a tighter one does on Pendulum"""
    max_snr: float | None = 500.0
    """soft upper bound of the fitted signal-to-noise ratio (same penalty; None: no bound).
    Without the two bounds the LML fit of Pendulum's reward can run off to a degenerate signal
    std, whose huge promised rewards the policy then chases"""
    variance_recalibration: float | None = None
    """largest scale of the held-out variance recalibration (models/calibration.py; None: off,
    the thesis): before each fit the newest real episode, predicted by the models fitted
    before it, picks per output group the scale k >= 1 of the predictive sd's epistemic part
    that fits it best, and the new fit's posterior covariance is multiplied by k^2. Not in
    the thesis; against random features' overconfidence far from the data"""
    reward: Literal["auto", "learned", "known"] = "auto"
    """learned: a BLR reward model; known: the task's torch reward function; auto: known when
    the user gave a reward_fn, learned otherwise"""
    reward_features: int = 150
    """D of the learned reward model"""
    reward_inputs: Literal["task", "sa", "sas"] = "task"
    """inputs of the learned reward model: sa = [s, a] (thesis), sas = [s, a, s'], task: what
    the task says its reward depends on (Task.reward_inputs)"""
    sample_reward: bool = True
    """sample imagined rewards from the reward predictive (seed code) instead of its mean"""
    reward_prior: RewardPrior | None = None
    """hand-set reward hyperparameters (None: fit them by LML)"""
    reward_prior_mean: Literal["data", "zero"] = "data"
    """the LML-fitted reward model's prior mean, where it returns off the data: ``data``, the
    mean reward it was fitted on (targets standardised); ``zero``, zero in raw reward units
    (targets scaled by their root mean square, not centred), the thesis's zero-mean weight
    prior (3.1) on the rewards as the env pays them. Thesis ambiguity: it says nothing of
    standardising the targets. After a random Pendulum episode at the bottom, ``data`` puts
    the unvisited upright at the bottom's mean, about -8 per step; ``zero`` there is optimism
    about every unvisited state, and no lever on Pendulum by episode 3 (docs/findings.md)"""
    reward_prior_check: float | None = 5.0
    """with a ``reward_prior``: once an observed reward lies more than this many predictive
    standard deviations from the hand-set model fitted on all data, the data have rejected the
    prior, and from then on the reward hyperparameters are fitted by LML (None: keep the
    hand-set ones, as the thesis's seed code). Not in the thesis; MountainCar used it until the
    terminal bonus replaced its hand-set prior (docs/findings.md)"""
    terminal_reward_scale: float | None = None
    """the size of the rewards the task pays when an episode ends (MountainCar: 100 at the
    goal), declared instead of hand-set reward hyperparameters. With it, the learned reward is
    the LML-fitted model of the rewards of non-terminal steps plus a terminal bonus ``b``
    paid on the imagined step that ends a particle (``imagined_termination`` must be on):
    ``b ~ N(scale, scale^2)`` a priori (optimistic: an ending not yet seen pays what the task
    can pay), updated by the rewards of the real terminal steps (their residuals from the step
    model, conjugate Gaussian); each particle draws its own ``b``.
    None: no terminal bonus (the thesis). Not in the thesis"""
    reward_optimism: float = 0.0
    """beta >= 0: with the learned reward, every imagined reward ``r`` gets ``beta`` epistemic
    standard deviations of the particle's reward model added, capped at the largest reward
    seen in the real data (a bonus never lowers ``r``, and never lifts it past that cap):
    ``r + max(0, min(beta sd, r_seen - r))``. Where the data have not been, the fitted reward
    model is often confident of the wrong value (Pendulum after a random episode at the
    bottom: the upright predicted at about -8 per step, the env pays 0), and the expected
    return of thesis eq. 3.3 gives no reason to go and see; the bonus makes unvisited states
    as good as their upper band, up to the best reward seen. Every imagined return the agent
    computes includes it (the fitness, the restart and incumbent judges, the dashboards'
    ``rollout/imagined_return_H``); ``scripts/diagnose.py`` reports the models' own, without
    it. 0: off (the thesis)"""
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
    rollout_dtype: Literal["float32", "float64"] = "float64"
    """dtype of the belief histories in imagined rollouts (the memory-bound part); features,
    means, variances, states and returns are float64 either way, and fits are always float64.
    float32 is a little faster (BENCHMARKS.md) and falls back to float64 where it is not
    trusted (belief.FLOAT32_MAX_PRIOR_QUAD)"""
    keep_incumbent: bool = True
    """after CMA-ES, re-evaluate its choice and the previous epoch's policy on fresh common
    random numbers (``eval_particles`` particles, ``incumbent_horizon`` steps) under the newly
    fitted models and keep the better one; from the second policy search on (the first has
    only the random initial policy to compare with). Not in the thesis: Algorithm 2 always
    takes the new policy, and a search restarted at sigma0 = 2 can end an epoch worse than it
    began"""
    incumbent_margin: float = 0.0
    """with ``keep_incumbent``: the candidate replaces the incumbent only if its imagined return
    beats the incumbent's by more than this many standard errors of the difference (the
    particle-wise differences: both run on the same starts and noise). 0: the higher return
    wins. Not in the thesis; a guard against replacing a policy on Monte Carlo noise"""
    incumbent_tolerance: float = 0.0
    """with ``keep_incumbent``: the candidate replaces the incumbent only if its imagined return
    beats the incumbent's by more than this fraction of the incumbent's ``|imagined return|``
    (and by ``incumbent_margin`` standard errors). 0: any win. Being relative to the
    return, it depends on the reward's offset: a constant added to every reward changes what
    it blocks (``incumbent_margin`` does not). Not in the thesis. Why: on a
    solved InvertedPendulum both policies' imagined returns sit at the maximum, and a
    candidate won by 0.0001-0.06 of 105.7 (many standard errors, since both run on the same
    draws) and then fell in the real episode (docs/findings.md)"""
    incumbent_bias_correction: bool = False
    """with ``keep_incumbent``: before the comparison, the incumbent's imagined return is
    corrected by the models' error on the incumbent's own last real episode, its real
    discounted return over the check's horizon minus its imagined return from that episode's
    start state (``cmaes/incumbent_bias``; ``cmaes/incumbent_return`` is the corrected value).
    One start's error stands in for the error over all starts. Skipped for an episode that
    stopped short of the horizon other than at a termination imagined particles observe. Not
    in the thesis. Why: once solved, the models underrate the policy that worked (imagined 101
    of a real 105.7 on InvertedPendulum), and a candidate they rate a little higher replaced
    it and fell. Measured, no lever: on Pendulum the errors are large and it locks policies in
    (docs/findings.md)"""
    incumbent_own_fit: bool = False
    """with ``keep_incumbent`` and the belief input on: a kept incumbent's belief input goes on
    tracking the posteriors of the fit it was chosen under (in the check's imagined rollouts
    and in real episodes), so that a kept policy behaves as when it was chosen; a newly chosen
    policy's tracks the current fit. Off: every policy's input tracks the current fit, and a
    refit changes what a kept policy does (docs/findings.md). Not in the thesis"""
    incumbent_horizon: int | Literal["episode"] | None = None
    """imagined steps of the incumbent check (None: ``horizon``). Longer than H, it judges the
    two policies on more of the episode than the fitness sees; steps of the agent, as
    ``horizon``. "episode": the agent's decisions per real episode (the env's time limit or
    ``max_episode_steps``, the smaller, over ``action_repeat``; Pendulum's 200,
    InvertedPendulum's 1000), resolved to that number when the agent is built, so that the
    check covers the episode under any ``action_repeat``; an env with neither limit is refused"""
    restarts: int = 0
    """extra CMA-ES searches per epoch, each from fresh N(0, 1) weights (CMAESTrainer.
    random_start), besides the one warm-started from the previous policy; the searches'
    results (and the incumbent, with ``keep_incumbent``) are then judged like the incumbent
    check and the best is kept. Not in the thesis (one warm-started search per epoch). Each
    costs a full ``cmaes.generations`` budget. Why: one search can settle in a basin whose
    policies all fail after the H imagined steps, and a warm start keeps it there"""
    fitness_draws: Literal["generation", "search"] = "generation"
    """when the fitness's start states and noise are drawn: afresh for every CMA-ES generation
    (every candidate of one generation sees the same ones), or once per epoch's policy search
    (the warm-started search and its restarts share them), so that the fitness is one
    deterministic function for all of it (common random numbers across generations, as
    PEGASUS, Ng & Jordan 2000). Not in the thesis, which does not say"""
    eval_episodes: int = 10
    """evaluation episodes after every real episode (fixed seeds)"""
    eval_particles: int = 100
    """particles of the incumbent and restart checks and of the logged imagined return"""
    snapshot_particles: int | None = None
    """with ``cmaes.snapshots`` > 1: particles of a first round of the restart judge, which
    picks each search's best vector (its reported one or an earlier snapshot) on one fresh
    draw, before the judge compares one vector per search on ``eval_particles``. Why: the
    judge's tracked rollouts over the episode cost the same per vector, and a full judge of
    every snapshot cost 1.3x a Pendulum run (docs/findings.md). None: every vector judged on
    ``eval_particles`` at once. Not in the thesis"""

    def __post_init__(self) -> None:
        if isinstance(self.cmaes, dict):
            object.__setattr__(self, "cmaes", CMAESConfig(**self.cmaes))
        if isinstance(self.reward_prior, dict):
            object.__setattr__(self, "reward_prior", RewardPrior(**self.reward_prior))
        if not isinstance(self.cmaes, CMAESConfig):
            raise ValueError(f"cmaes must be a CMAESConfig, received {self.cmaes!r}")
        if self.reward_prior is not None and not isinstance(self.reward_prior, RewardPrior):
            raise ValueError(
                f"reward_prior must be a RewardPrior or None, received {self.reward_prior!r}"
            )
        check_fields(self)  # types: bools are bools, ints ints, floats finite
        lows = {
            "episodes": 1, "random_episodes": 1, "random_action_hold": 1, "horizon": 1,
            "particles": 1, "features": 1, "reward_features": 1, "fit_iterations": 0,
            "eval_episodes": 0, "eval_particles": 1, "restarts": 0, "max_episode_steps": 1,
            "incumbent_horizon": 1, "belief_dim": 1, "feature_draws": 1, "action_repeat": 1,
            "horizon_max": 1, "snapshot_particles": 1,
        }  # fmt: skip
        for name, low in lows.items():
            value = getattr(self, name)
            if value is not None and value != "episode" and value < low:
                raise ValueError(f"{name} must be an integer >= {low}, received {value}")
        for name in ("particles", "eval_particles"):
            if getattr(self, name) < self.feature_draws:
                raise ValueError(
                    f"{name} ({getattr(self, name)}) must be >= feature_draws "
                    f"({self.feature_draws}): every feature draw needs a particle"
                )
        if self.snapshot_particles is not None:
            if self.cmaes.snapshots == 1:
                raise ValueError(
                    f"snapshot_particles={self.snapshot_particles} screens CMA-ES snapshots, and "
                    "cmaes.snapshots=1 hands the judge none: set cmaes.snapshots > 1 or drop "
                    "snapshot_particles"
                )
            if self.snapshot_particles < self.feature_draws:
                raise ValueError(
                    f"snapshot_particles ({self.snapshot_particles}) must be >= feature_draws "
                    f"({self.feature_draws}): every feature draw needs a particle"
                )
        if self.max_episode_steps is not None and self.max_episode_steps % self.action_repeat:
            raise ValueError(
                f"max_episode_steps ({self.max_episode_steps}) must be a multiple of "
                f"action_repeat ({self.action_repeat}): each action is held that many env steps"
            )
        if self.horizon_max is not None and self.horizon_max <= self.horizon:
            raise ValueError(
                f"horizon_max ({self.horizon_max}) must exceed horizon ({self.horizon}) for the "
                "horizon to grow: raise it, or set horizon_max=None for a fixed horizon"
            )
        if self.random_episodes > self.episodes:
            raise ValueError(
                f"random_episodes ({self.random_episodes}) cannot exceed episodes ({self.episodes})"
            )
        if not 0.0 <= self.visited_starts <= 1.0:
            raise ValueError(f"visited_starts must be in [0, 1], received {self.visited_starts}")
        if not 0.0 <= self.continued_starts < 1.0:
            raise ValueError(
                f"continued_starts must be in [0, 1), received {self.continued_starts}"
            )
        if self.continued_starts > 0:
            n = self.continued_particles
            if not 1 <= n < self.particles:
                raise ValueError(
                    f"continued_starts={self.continued_starts} of particles={self.particles} "
                    f"continues {n} particles; it must be 1 to {self.particles - 1}: set it "
                    f"near k / {self.particles} for k continued particles, or 0 for none"
                )
            if self.fitness_draws != "generation":
                raise ValueError(
                    "continued_starts needs fitness_draws='generation' (continued particles "
                    "start from the previous generation's rollout): set continued_starts=0 "
                    "to draw the fitness once per search"
                )
        if self.continued_weights != "equal" and self.continued_starts == 0:
            raise ValueError(
                f"continued_weights={self.continued_weights!r} weights continued particles, "
                f"which continued_starts=0 turns off: set continued_starts > 0 or drop "
                f"continued_weights"
            )
        if not 0.0 < self.gamma <= 1.0:
            raise ValueError(f"gamma must be in (0, 1], received {self.gamma}")
        if self.incumbent_margin < 0:
            raise ValueError(
                f"incumbent_margin must be >= 0 (standard errors), received {self.incumbent_margin}"
            )
        if not 0.0 <= self.incumbent_tolerance < 1.0:
            raise ValueError(
                f"incumbent_tolerance must be in [0, 1) (a fraction of the incumbent's imagined "
                f"return), received {self.incumbent_tolerance}"
            )
        incumbent_options = {
            "incumbent_margin": self.incumbent_margin > 0,
            "incumbent_tolerance": self.incumbent_tolerance > 0,
            "incumbent_own_fit": self.incumbent_own_fit,
            "incumbent_bias_correction": self.incumbent_bias_correction,
        }
        if not self.keep_incumbent and any(incumbent_options.values()):
            name = next(k for k, on in incumbent_options.items() if on)
            raise ValueError(
                f"{name} applies to the incumbent check, which keep_incumbent=False turns off: "
                f"drop {name} or set keep_incumbent=True"
            )
        check_steps = self.incumbent_horizon or self.horizon
        if check_steps == "episode":
            check_steps = self.max_decisions or 0  # the env's own limit: checked by the agent
        if self.incumbent_bias_correction and (self.max_decisions or check_steps) < check_steps:
            raise ValueError(
                f"incumbent_bias_correction compares the incumbent's real return over the "
                f"check's {check_steps} steps, and max_episode_steps ends episodes after "
                f"{self.max_decisions}: set incumbent_horizon <= {self.max_decisions}"
            )
        if self.incumbent_own_fit and not self.belief_input:
            raise ValueError(
                "incumbent_own_fit keeps a kept policy's belief input on its own fit, and "
                "belief_input=False gives the policy none: drop incumbent_own_fit or set "
                "belief_input=True"
            )
        if self.reward_linear_features and self.reward_prior is not None:
            raise ValueError(
                "reward_linear_features needs an LML-fitted reward model, and reward_prior "
                "hand-sets its hyperparameters: drop one of them"
            )
        if self.reward_prior_mean != "data" and self.reward_prior is not None:
            raise ValueError(
                f"reward_prior_mean={self.reward_prior_mean!r} is a setting of the LML-fitted "
                "reward model, and reward_prior hand-sets its hyperparameters in raw units "
                "(prior mean zero): drop one of them"
            )
        if self.reward_prior_check is not None and self.reward_prior_check <= 0:
            raise ValueError(
                f"reward_prior_check must be > 0 (predictive standard deviations) or None, "
                f"received {self.reward_prior_check}"
            )
        if self.terminal_reward_scale is not None and self.terminal_reward_scale <= 0:
            raise ValueError(
                f"terminal_reward_scale must be > 0 or None, received {self.terminal_reward_scale}"
            )
        if self.reward_optimism < 0:
            raise ValueError(
                f"reward_optimism must be >= 0 (epistemic standard deviations), received "
                f"{self.reward_optimism}"
            )
        if self.noise_std_floor <= 0:
            raise ValueError(f"noise_std_floor must be > 0, received {self.noise_std_floor}")
        for name in (
            "max_lengthscale",
            "reward_max_lengthscale",
            "max_snr",
            "variance_recalibration",
        ):
            v = getattr(self, name)
            if v is not None and v <= 1:
                raise ValueError(f"{name} must be > 1 or None, received {v}")
        if not self.hidden or any(h < 1 for h in self.hidden):
            raise ValueError(
                f"hidden must be non-empty positive layer sizes, received {self.hidden}"
            )

    @property
    def continued_particles(self) -> int:
        """How many of the P particles continue imagined episodes (``continued_starts``)."""
        return round(self.particles * self.continued_starts)

    @property
    def max_decisions(self) -> int | None:
        """The agent's actions per real episode at most (``max_episode_steps`` over
        ``action_repeat``; None: the env's own limit)."""
        if self.max_episode_steps is None:
            return None
        return self.max_episode_steps // self.action_repeat

    def replace(self, **changes: Any) -> BPSConfig:
        """A copy with ``changes``; nested configs (cmaes, reward_prior) take dicts of their
        own fields, merged into the current values."""
        for name, cls in (("cmaes", CMAESConfig), ("reward_prior", RewardPrior)):
            if isinstance(changes.get(name), dict):
                current = getattr(self, name)
                base = dataclasses.asdict(current) if current is not None else {}
                changes[name] = cls(**{**base, **changes[name]})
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
        if isinstance(d.get("hidden"), list):
            d["hidden"] = tuple(d["hidden"])
        return cls(**d)
