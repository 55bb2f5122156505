"""Batched imagined rollouts: the fitness of thesis eq. 3.3 for a whole CMA-ES population.

``evaluate(thetas (C, n), start_states (P, S)) -> (C,)``: the mean over P particles of the
discounted return ``sum_t gamma^t r_t`` over H steps, with ``s_{t+1}`` sampled from the learned
dynamics' predictive and, with belief tracking on, every particle's posterior updated with its
own imagined transition at every step (thesis eq. 3.3). All C x P particles run as one batch:
one batched matmul per policy layer and per model operation, a Python loop over the H steps
only.

Common random numbers: all candidates see the same start states and the same standard-normal
draws (per step, group, particle), so that fitness differences come from the policies.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor

from bayes_policy_search.belief import Prediction, TrackedPosterior, resolve_kernel
from bayes_policy_search.belief_embedding import BeliefEmbedding
from bayes_policy_search.models.regressor import BLRRegressor
from bayes_policy_search.policy import PopulationPolicy

RewardFn = Callable[[Tensor, Tensor, Tensor], Tensor]


@dataclass(frozen=True)
class RolloutNoise:
    """Standard-normal draws shared by all candidates: ``dynamics (H, G, P, M)`` and
    ``reward (H, G_r, P, M_r)`` (or None with a known reward)."""

    dynamics: Tensor
    reward: Tensor | None
    terminal: Tensor | None = None  # (P,) draws of each particle's terminal bonus


@dataclass
class RolloutResult:
    returns: Tensor  # (C,) mean discounted return over particles
    particle_returns: Tensor  # (C, P)
    states: Tensor | None = None  # (C, P, H + 1, S) when record=True; an ended particle stays put
    actions: Tensor | None = None  # (C, P, H, A)
    rewards: Tensor | None = None  # (C, P, H)
    end_states: Tensor | None = None  # (C, P, S) the states after the H steps (or at the end)
    alive: Tensor | None = None  # (C, P) bool: not ended (termination, boundary) after H steps
    float64_rerun: bool = False  # the float32 history was not trusted: computed in float64


class RolloutEngine:
    """Imagined rollouts under fitted models, batched over candidates x particles.

    Args:
        dynamics: fitted regressor of the next state from ``[s, a]`` (``delta`` or absolute).
        policy: a :class:`~bayes_policy_search.policy.PopulationPolicy`.
        horizon: H.
        gamma: discount.
        reward_model: fitted regressor of the reward from ``[s, a]`` (``reward_inputs="sa"``)
            or ``[s, a, s']`` (``"sas"``); or None with ``reward_fn``.
        reward_fn: known torch reward ``(s, a, s') -> r``.
        sample_reward: sample the learned reward from its predictive (seed code) or use the mean.
        aleatoric: draw imagined steps (and sampled rewards) from the whole predictive,
            ``noise_var (1 + quad)`` (the thesis); False: from its epistemic part
            ``noise_var quad`` only (``BPSConfig.imagined_noise``).
        track_belief: update every particle's posteriors at every step (thesis eq. 3.3); off,
            every step predicts under the fitted posterior ("sans hyperstate").
        embedding: the belief embedding fed to the policy, or None for a state-only policy.
        state_low, state_high: optional bounds; imagined states are clipped to them (the env's
            observation bounds, where finite).
        terminal_fn: optional ``(s, a, s') -> bool`` termination of the env (e.g. MountainCar's
            goal): a particle that terminates earns no reward after that step, as the real
            episode would end. None: rollouts never end (the thesis, section 4.2).
        boundary_fn: optional ``(s, a, s') -> bool``: the particle reached a hard limit of
            the env the model cannot learn (Task.boundary_fn, e.g. a cart's rail end); it
            earns that step's reward and nothing after, and no terminal bonus. None: none.
        terminal_bonus: with ``terminal_fn``, ``(mean, variance)`` of a reward paid on the
            step that ends a particle, each particle drawing its own (``BPSConfig.
            terminal_reward_scale``; not in the thesis). None: none.
        reward_optimism: with a learned reward, ``(beta, cap)``: each imagined reward ``r``
            becomes ``r + max(0, min(beta sd, cap - r))``, ``sd`` the particle's epistemic
            standard deviation of that reward under its own posterior (``BPSConfig.
            reward_optimism``; not in the thesis). None: none.
        dtype: of the belief histories (see
            :class:`~bayes_policy_search.belief.TrackedPosterior`); float32 is faster (see
            BENCHMARKS.md). Features, states, means, variances and returns are float64 either way.
        kernel: of the history products (see
            :class:`~bayes_policy_search.belief.TrackedPosterior`): ``"auto"`` (the fused numba
            kernel on the CPU with one torch thread, torch ops otherwise), ``"fused"`` or
            ``"torch"``.
        input_models: the fitted regressors (dynamics, then reward if learned) whose
            per-particle posteriors the embedding sees, tracked with the same imagined
            transitions as the simulating models' (``BPSConfig.incumbent_own_fit``: the fit a
            kept policy was chosen under); None: the simulating models' own posteriors.
        skip_ended: spend little on particles that have ended (``terminal_fn``,
            ``boundary_fn``): the fused kernel skips their histories, and a rollout whose
            particles have all ended stops (``record=False``). Returns, end states and
            recorded running particles are bit for bit those of False, which computes every
            particle to the horizon (the reference; ``scripts/bench.py ended``).
    """

    def __init__(
        self,
        dynamics: BLRRegressor,
        policy: PopulationPolicy,
        *,
        horizon: int,
        gamma: float,
        reward_model: BLRRegressor | None = None,
        reward_fn: RewardFn | None = None,
        reward_inputs: str = "sa",
        sample_reward: bool = True,
        aleatoric: bool = True,
        track_belief: bool = True,
        embedding: BeliefEmbedding | None = None,
        state_low: Tensor | None = None,
        state_high: Tensor | None = None,
        terminal_fn: RewardFn | None = None,
        boundary_fn: RewardFn | None = None,
        terminal_bonus: tuple[float, float] | None = None,
        reward_optimism: tuple[float, float] | None = None,
        dtype: torch.dtype = torch.float64,
        device: torch.device | str = "cpu",
        kernel: str = "auto",
        input_models: list[BLRRegressor] | None = None,
        skip_ended: bool = True,
    ) -> None:
        if int(horizon) < 1:
            raise ValueError(f"horizon must be >= 1, received {horizon}")
        if not 0.0 < float(gamma) <= 1.0:
            raise ValueError(f"gamma must be in (0, 1], received {gamma}")
        if (reward_model is None) == (reward_fn is None):
            raise ValueError("pass exactly one of reward_model (learned) or reward_fn (known)")
        if reward_inputs not in ("sa", "sas"):
            raise ValueError(f"reward_inputs must be 'sa' or 'sas', received {reward_inputs!r}")
        if dtype not in (torch.float32, torch.float64):
            raise ValueError(
                f"dtype must be torch.float32 or torch.float64 (the belief history), received "
                f"{dtype}"
            )
        if (embedding is None) != (policy.belief_dim == 0):
            raise ValueError(
                f"policy.belief_dim={policy.belief_dim} but embedding is "
                f"{'None' if embedding is None else f'K={embedding.dim}'}: they must agree"
            )
        if embedding is not None and embedding.dim != policy.belief_dim:
            raise ValueError(
                f"embedding dim K={embedding.dim} != policy.belief_dim={policy.belief_dim}"
            )
        self.dynamics, self.policy = dynamics, policy
        self.horizon, self.gamma = int(horizon), float(gamma)
        self.reward_model, self.reward_fn = reward_model, reward_fn
        self.reward_inputs = reward_inputs
        self.sample_reward = bool(sample_reward)
        self.aleatoric = bool(aleatoric)
        self.track_belief = bool(track_belief)
        self.embedding = embedding
        self.dtype, self.device = dtype, torch.device(device)
        resolve_kernel(kernel, self.device)  # a clear error now, not at the first rollout
        self.kernel = kernel
        self.state_dim = dynamics.out_dim
        self.action_dim = dynamics.in_dim - dynamics.out_dim
        kw = {"dtype": torch.float64, "device": self.device}
        self.state_low = None if state_low is None else torch.as_tensor(state_low).to(**kw)
        self.state_high = None if state_high is None else torch.as_tensor(state_high).to(**kw)
        self.discounts = [self.gamma**t for t in range(self.horizon)]
        self.terminal_fn, self.boundary_fn = terminal_fn, boundary_fn
        if terminal_bonus is not None and (terminal_fn is None or float(terminal_bonus[1]) < 0):
            raise ValueError(
                "terminal_bonus needs a terminal_fn and a (mean, variance >= 0), received "
                f"{terminal_bonus} with terminal_fn {terminal_fn}"
            )
        self.terminal_bonus = terminal_bonus
        if reward_optimism is not None:
            beta, cap = (float(v) for v in reward_optimism)
            if reward_model is None or not (beta >= 0 and math.isfinite(beta)):
                raise ValueError(
                    "reward_optimism needs a learned reward_model and (beta >= 0, cap), "
                    f"received {reward_optimism} with reward_model {reward_model}"
                )
            if not math.isfinite(cap):
                raise ValueError(f"reward_optimism: cap must be finite, received {cap}")
            reward_optimism = (beta, cap)
        self.reward_optimism = reward_optimism
        if input_models is not None:
            _check_input_models(input_models, dynamics, reward_model, embedding)
        self.input_models = None if input_models is None else list(input_models)
        self.skip_ended = bool(skip_ended)
        self._float64_fallback = False
        # history buffers, reused from one evaluate to the next (one dict per tracked model)
        self._workspace: dict[str, dict] = _empty_workspace()

    def __getstate__(self) -> dict:
        """Pickled without the history buffers (rebuilt on first use), for worker processes."""
        state = dict(self.__dict__)
        state["_workspace"] = _empty_workspace()
        return state

    # ------------------------------------------------------------------ noise
    def draw_noise(self, num_particles: int, generator: torch.Generator) -> RolloutNoise:
        """Standard-normal draws for one generation (common random numbers)."""
        H, P = self.horizon, int(num_particles)
        d = self.dynamics
        dyn = torch.randn(
            H, d.num_groups, P, d.targets_per_group, generator=generator, dtype=torch.float64
        )
        rew = None
        if self.reward_model is not None:
            r = self.reward_model
            rew = torch.randn(
                H, r.num_groups, P, r.targets_per_group, generator=generator, dtype=torch.float64
            )
        term = None
        if self.terminal_bonus is not None:
            term = torch.randn(P, generator=generator, dtype=torch.float64)
        return RolloutNoise(dyn, rew, term)

    # ------------------------------------------------------------------ evaluate
    @torch.no_grad()
    def evaluate(
        self,
        thetas: Tensor,
        start_states: Tensor,
        noise: RolloutNoise,
        *,
        record: bool = False,
    ) -> RolloutResult:
        """Fitness of C candidates: ``thetas (C, n)``, ``start_states (P, S)``.

        With a float32 history, a generation whose particles went where float32 is not
        trusted (see :data:`~bayes_policy_search.belief.FLOAT32_MAX_PRIOR_QUAD`), or whose
        returns are not finite, is computed again in float64 (``result.float64_rerun``), and so
        is every later generation of this engine: the models that sent particles there are
        the same for the rest of the epoch."""
        if self._float64_fallback:
            result, _ = self._evaluate(thetas, start_states, noise, record, torch.float64)
            result.float64_rerun = True
            return result
        result, trusted = self._evaluate(thetas, start_states, noise, record, self.dtype)
        if self.dtype != torch.float64 and not (trusted and torch.isfinite(result.returns).all()):
            self._float64_fallback = True
            result, _ = self._evaluate(thetas, start_states, noise, record, torch.float64)
            result.float64_rerun = True
        return result

    def _evaluate(
        self,
        thetas: Tensor,
        start_states: Tensor,
        noise: RolloutNoise,
        record: bool,
        dtype: torch.dtype,
    ) -> tuple[RolloutResult, bool]:
        thetas = torch.as_tensor(thetas)
        if thetas.dim() != 2 or thetas.shape[1] != self.policy.num_params:
            raise ValueError(
                f"thetas must be (C, n={self.policy.num_params}), received {tuple(thetas.shape)}"
            )
        if start_states.dim() != 2 or start_states.shape[1] != self.state_dim:
            raise ValueError(
                f"start_states must be (P, S={self.state_dim}), received "
                f"{tuple(start_states.shape)}"
            )
        C, P, H = thetas.shape[0], start_states.shape[0], self.horizon
        if noise.dynamics.shape[0] != H or noise.dynamics.shape[2] != P:
            raise ValueError(
                f"noise was drawn for H={noise.dynamics.shape[0]}, P={noise.dynamics.shape[2]}; "
                f"this rollout has H={H}, P={P}"
            )
        B = C * P
        kw = {"dtype": torch.float64, "device": self.device}  # states, means, rewards
        pdtype = self.policy.get_flat().dtype
        thetas = thetas.to(dtype=pdtype, device=self.device)
        cap = H if self.track_belief else 0
        hist = {"dtype": dtype, "device": self.device, "kernel": self.kernel}
        dyn = TrackedPosterior(
            self.dynamics, B, capacity=cap, track=self.track_belief,
            workspace=self._workspace["dynamics"], **hist,
        )  # fmt: skip
        beliefs = [dyn]
        rew = None
        if self.reward_model is not None:
            rew = TrackedPosterior(
                self.reward_model, B, capacity=cap, track=self.track_belief,
                workspace=self._workspace["reward"], **hist,
            )  # fmt: skip
            beliefs.append(rew)
        inputs = beliefs  # the posteriors the embedding sees
        if self.input_models is not None and self.embedding is not None:
            ws_in = self._workspace
            inputs = [
                TrackedPosterior(m, B, capacity=cap, track=self.track_belief, workspace=ws, **hist)
                for m, ws in zip(self.input_models, (ws_in["input0"], ws_in["input1"]))
            ]
        dyn_eps = _expand_noise(noise.dynamics.to(**kw), C)  # (H, G, B, M), shared over C
        rew_eps = None if noise.reward is None else _expand_noise(noise.reward.to(**kw), C)
        low, high = self.state_low, self.state_high

        s = start_states.to(**kw).unsqueeze(0).expand(C, P, self.state_dim).reshape(B, -1)
        total = torch.zeros(B, **kw)
        ends_at = (self.terminal_fn, self.boundary_fn)
        alive = None if ends_at == (None, None) else torch.ones(B, **kw)
        bonus = None
        if self.terminal_bonus is not None:
            if noise.terminal is None or noise.terminal.shape != (P,):
                raise ValueError("noise.terminal must be (P,) draws: use engine.draw_noise")
            mean, var = (float(v) for v in self.terminal_bonus)
            bonus = (mean + var**0.5 * noise.terminal.to(**kw)).repeat(C)  # (B,), as s is laid out
        if record:
            states = [s.reshape(C, P, -1)]
            actions, rewards = [], []
        skip = alive is not None and self.skip_ended
        for t in range(H):
            if skip and not record and not bool(alive.any()):
                break  # every particle has ended: the steps left add nothing, move nothing
            e = None
            if self.embedding is not None:
                e = self.embedding(inputs).reshape(C, P, -1).to(pdtype)
            a = self.policy.population_forward(thetas, s.reshape(C, P, -1).to(pdtype), e)
            a = a.reshape(B, -1).to(torch.float64)
            if not torch.isfinite(a).all():
                raise ValueError(
                    f"the policy returned non-finite actions at imagined step {t} (of "
                    f"{int((~torch.isfinite(a)).any(-1).sum())} of {B} particles); check its "
                    f"forward"
                )
            x = torch.cat([s, a], dim=-1)
            # the particles still running: an ended one's prediction is read by no one (its
            # state stays put, its reward is 0), so the fused kernel skips its history (its
            # features are still computed: a GEMM over fewer rows would change the others'
            # round-off, and with it every later generation of a search)
            live = alive > 0 if skip else None
            # dynamics: predict, sample s' from the predictive, BayesUpdate (thesis eq. 3.3)
            pred = dyn.predict(dyn.features(x), live)
            y = dyn.sample(pred, dyn_eps[t], self.aleatoric)
            dyn.observe(pred, y)
            s_next = self.dynamics.outputs(x, self.dynamics.ungrouped(y))
            if low is not None:
                s_next = torch.clamp(s_next, low, high)
            if alive is not None:  # an ended particle stays where it ended: past the
                # end its state is no one's, and off the data a model with a linear part
                # (config.linear_features) would carry it to inf
                s_next = torch.where(alive[:, None] > 0, s_next, s)
            # reward
            if rew is not None:
                xr = x if self.reward_inputs == "sa" else torch.cat([x, s_next], dim=-1)
                pred_r = rew.predict(rew.features(xr), live)
                y_r = pred_r.mean
                if self.sample_reward:
                    y_r = rew.sample(pred_r, rew_eps[t], self.aleatoric)
                rew.observe(pred_r, y_r)
                r = self.reward_model.outputs(xr, self.reward_model.ungrouped(y_r)).squeeze(-1)
                if self.reward_optimism is not None:
                    r = r + self._optimism(rew, pred_r, r)
            else:
                r = self.reward_fn(s, a, s_next)
                if not torch.isfinite(r).all():
                    i = int((~torch.isfinite(r)).nonzero()[0, 0])
                    raise ValueError(
                        f"reward_fn returned {float(r[i])} at imagined step {t} for s = "
                        f"{s[i].tolist()}, a = {a[i].tolist()}; it must be finite"
                    )
            if alive is not None:  # no reward after the step that ended the episode
                r = r * alive
                if self.terminal_fn is not None:
                    ends = alive * self.terminal_fn(s, a, s_next)
                    if bonus is not None:  # paid on the step that ends the particle
                        r = r + ends * bonus
                    alive = alive - ends
                if self.boundary_fn is not None:  # at a wall: this step's reward, then none
                    alive = alive * torch.logical_not(self.boundary_fn(s, a, s_next))
            if inputs is not beliefs:
                self._observe_inputs(inputs, x, s_next, live)
            total += self.discounts[t] * r
            if record:
                states.append(s_next.reshape(C, P, -1))
                actions.append(a.reshape(C, P, -1))
                rewards.append(r.reshape(C, P))
            s = s_next
        per_particle = total.reshape(C, P)
        result = RolloutResult(per_particle.mean(-1), per_particle)
        result.end_states = s.reshape(C, P, -1)  # where continued particles go on from
        ended = torch.zeros(B, dtype=torch.bool, device=self.device)
        result.alive = (ended if alive is None else alive <= 0).logical_not().reshape(C, P)
        if record:
            result.states = torch.stack(states, 2)
            result.actions = torch.stack(actions, 2)
            result.rewards = torch.stack(rewards, 2)
        tracked = beliefs if inputs is beliefs else beliefs + inputs
        return result, all(b.float32_trusted for b in tracked)

    def _optimism(self, rew: TrackedPosterior, pred: Prediction, r: Tensor) -> Tensor:
        """The optimistic bonus ``max(0, min(beta sd, cap - r))`` of rewards ``r (B,)``:
        ``sd`` is the epistemic standard deviation ``sqrt(noise_var quad)`` of each particle's
        reward under its own posterior, in raw units. The one home of
        ``BPSConfig.reward_optimism``; the posterior still observes the reward drawn without
        it, so the bonus never feeds back into the belief."""
        beta, cap = self.reward_optimism
        var = rew.noise_var[:, None] * pred.quad  # (1, B) normalised units
        sd = var.sqrt().squeeze(0) * self.reward_model.y_std.to(var)
        return torch.minimum(beta * sd, cap - r).clamp_min(0.0)

    def _observe_inputs(
        self, inputs: list[TrackedPosterior], x: Tensor, s_next: Tensor, live: Tensor | None
    ) -> None:
        """BayesUpdate of the input models' posteriors with the imagined transition
        ``x = [s, a] -> s_next``, as a real episode's belief under those models would take
        it (``WorldModel.observe``). The reward posterior takes its own prediction (zero
        residual): only its covariance enters the embedding."""
        assert self.input_models is not None
        dyn = self.input_models[0]
        pred = inputs[0].predict(inputs[0].features(x), live)
        inputs[0].observe(pred, dyn.grouped(dyn.targets(x, s_next)))
        if len(inputs) > 1:
            xr = x if self.reward_inputs == "sa" else torch.cat([x, s_next], dim=-1)
            pred_r = inputs[1].predict(inputs[1].features(xr), live)
            inputs[1].observe(pred_r, pred_r.mean)


def _empty_workspace() -> dict[str, dict]:
    return {"dynamics": {}, "reward": {}, "input0": {}, "input1": {}}


def _check_input_models(
    models: list[BLRRegressor],
    dynamics: BLRRegressor,
    reward_model: BLRRegressor | None,
    embedding: BeliefEmbedding | None,
) -> None:
    """Input models must be laid out as the simulating ones, so the embedding fits both."""
    sim = [dynamics] + ([reward_model] if reward_model is not None else [])
    shape = lambda m: (m.in_dim, m.out_dim, m.num_groups, m.feature_dim)  # noqa: E731
    if [shape(m) for m in models] != [shape(m) for m in sim]:
        raise ValueError(
            "input_models must match the simulating models (dynamics, then the learned "
            f"reward) in inputs, outputs, groups and features: {[shape(m) for m in models]} "
            f"against {[shape(m) for m in sim]}"
        )
    if embedding is None:
        raise ValueError("input_models need a belief embedding (the policy's belief input)")


def _expand_noise(eps: Tensor, C: int) -> Tensor:
    """``(H, G, P, M) -> (H, G, C * P, M)``: the same draws for every candidate."""
    H, G, P, M = eps.shape
    return eps.unsqueeze(2).expand(H, G, C, P, M).reshape(H, G, C * P, M)
