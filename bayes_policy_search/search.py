"""Policy search (Algorithm 2, line 5): CMA-ES on the imagined return of thesis eq. 3.3, with
restarts, restart judging, the incumbent check and continued particles, on rollout engines it
is handed.

Common random numbers: every candidate of a generation sees the same start states and noise
(with ``config.fitness_draws = "search"``, every candidate of the whole search does).
The judging of restarts and of the incumbent uses fresh draws, independent of the ones CMA-ES
selected on, so no score carries the optimiser's selection bias.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from bayes_policy_search.config import BPSConfig
from bayes_policy_search.continued_starts import ContinuedStarts
from bayes_policy_search.evaluation import Episode
from bayes_policy_search.optim.cmaes import CMAESResult, CMAESTrainer
from bayes_policy_search.parallel import SharedEngine, check_shareable
from bayes_policy_search.rollout import RolloutEngine, RolloutNoise

StartSampler = Callable[[int, torch.Generator], Tensor]


def _judged_vectors(result: CMAESResult) -> list[Tensor]:
    """One search's vectors for the judge: its reported ``theta``, then its earlier snapshots."""
    return [torch.as_tensor(t, dtype=torch.float64) for t in result.snapshots[::-1]]


class PolicySearch:
    """One epoch's policy search.

    Args:
        config: the agent's config (``cmaes``, ``particles``, ``restarts``, ``keep_incumbent``,
            ``incumbent_margin``, ``eval_particles``).
        cmaes: the CMA-ES trainer (owns its RNG).
        generator: the stream of start states and rollout noise.
        sample_starts: ``(P, generator) -> (P, S)`` start states of imagined rollouts.
        episode_steps: decisions per real episode (None: unknown), where continued particles
            (``config.continued_starts``) stop.
    """

    def __init__(
        self,
        config: BPSConfig,
        cmaes: CMAESTrainer,
        generator: torch.Generator,
        sample_starts: StartSampler,
        episode_steps: int | None = None,
    ) -> None:
        self.config, self.cmaes = config, cmaes
        self.generator, self.sample_starts = generator, sample_starts
        self.episode_steps = episode_steps

    def run(
        self,
        x0: Tensor,
        engine: RolloutEngine,
        judge_engine: RolloutEngine,
        *,
        check_incumbent: bool,
        on_generation: Callable[[dict[str, Any]], None] | None = None,
        incumbent_engine: RolloutEngine | None = None,
        last_episode: tuple[Tensor, float] | None = None,
        sample_starts: StartSampler | None = None,
    ) -> tuple[Tensor, dict[str, float]]:
        """CMA-ES from ``x0 (n,)`` (warm start) plus ``config.restarts`` searches from fresh
        weights on ``engine`` (whose ``horizon`` is this epoch's H), the best judged on
        ``judge_engine``; then, with ``check_incumbent``, the
        check against ``x0`` (run on ``incumbent_engine`` where given, and given
        ``last_episode``: see :meth:`incumbent_check`). Returns the chosen ``(n,)`` vector and
        ``cmaes/*`` scalars.

        ``sample_starts``: this epoch's start states for the searches, the judge and the check
        (None: the one given at construction); a picklable one (``WorldModel.start_sampler``) lets a
        :class:`~bayes_policy_search.parallel.SharedEngine` run the searches side by side.
        Each search draws from its own streams (:func:`search_jobs`), so the result is the
        same wherever the searches run."""
        c = self.config
        sampler = self.sample_starts if sample_starts is None else sample_starts
        jobs = search_jobs(self, x0, sampler, engine)
        outcomes = _run_jobs(jobs, engine, on_generation)
        result = outcomes[0].result
        for o in outcomes[1:]:
            if o.result.best_fitness > result.best_fitness:
                result = o.result  # the logged fitness scalars follow the best search
        if any(o.float64 for o in outcomes):  # the rest of the epoch in float64, as one
            if isinstance(engine, SharedEngine):  # search that fell back makes it in one
                engine.use_float64()  # process: here and in every worker's copy
            elif not _float64(engine):
                engine._float64_fallback = True
        pools = [_judged_vectors(o.result) for o in outcomes]  # per search: reported, earlier
        theta = pools[0][0]
        scalars: dict[str, float] = {}
        if sum(len(p) for p in pools) > 1:
            theta, check = self.select_restart(pools, judge_engine, sampler)
            scalars.update(check)
        if check_incumbent:
            theta, check = self.incumbent_check(
                x0.to(torch.float64), theta, judge_engine, incumbent_engine, last_episode,
                sampler,
            )  # fmt: skip
            scalars.update(check)
        last = result.history[-1]
        scalars.update(
            {
                "cmaes/best_fitness": result.best_fitness,
                "cmaes/mean_fitness": last["mean"],
                "cmaes/sigma": last["sigma"],
                "cmaes/nonfinite": float(sum(h["n_nonfinite"] for h in result.history)),
                "cmaes/float64_reruns": float(sum(o.reruns for o in outcomes)),
            }
        )
        if c.continued_starts > 0:  # imagined steps behind the warm search's continued
            scalars["cmaes/continued_start_steps"] = outcomes[0].continued_steps  # particles
        return theta, scalars

    def judge(
        self,
        thetas: list[Tensor],
        engine: RolloutEngine,
        particles: int | None = None,
        sample_starts: StartSampler | None = None,
    ) -> Tensor:
        """Imagined returns ``(len(thetas), P)`` of flat policies on one fresh draw of start
        states (``sample_starts``; None: the construction one) and noise, ``P = particles``
        (None: ``config.eval_particles``)."""
        P = self.config.eval_particles if particles is None else particles
        s0 = (sample_starts or self.sample_starts)(P, self.generator)
        noise = engine.draw_noise(P, self.generator)
        stacked = torch.stack([torch.as_tensor(t) for t in thetas]).to(engine.device, torch.float64)
        return engine.evaluate(stacked, s0, noise).particle_returns.cpu()

    def incumbent_check(
        self,
        incumbent: Tensor,
        candidate: Tensor,
        engine: RolloutEngine,
        incumbent_engine: RolloutEngine | None = None,
        last_episode: tuple[Tensor, float] | None = None,
        sample_starts: StartSampler | None = None,
    ) -> tuple[Tensor, dict[str, float]]:
        """The better of two flat policies (``config.keep_incumbent``). Ties go to the
        candidate; with ``config.incumbent_margin`` > 0 it must win by that many standard
        errors of the particle-wise difference (both run on the same starts and noise), with
        ``config.incumbent_tolerance`` > 0 by that fraction of ``|incumbent return|``. With
        ``incumbent_engine`` the incumbent runs there (its belief input on the fit it was
        chosen under, ``config.incumbent_own_fit``), on the same starts and noise.

        ``sample_starts``: where the check's start states come from (None: the construction
        one). ``last_episode``: the incumbent's own last real episode as ``(start state, real
        return over the check's horizon)`` (``WorldModel.last_episode_return``). With
        ``config.incumbent_bias_correction`` the incumbent's imagined return is corrected by
        the models' error on that episode, ``real - imagined from its start``, before the
        comparison: where the models underrate a policy that worked, a candidate they rate
        alike no longer replaces it."""
        if incumbent_engine is None:
            returns = self.judge([incumbent, candidate], engine, None, sample_starts)  # (2, P)
        else:
            P = self.config.eval_particles
            s0 = (sample_starts or self.sample_starts)(P, self.generator)
            noise = engine.draw_noise(P, self.generator)
            returns = torch.cat(
                [
                    e.evaluate(
                        t.reshape(1, -1).to(e.device, torch.float64), s0, noise
                    ).particle_returns.cpu()
                    for e, t in ((incumbent_engine, incumbent), (engine, candidate))
                ]
            )
        inc_ret, cand_ret = returns.mean(-1).tolist()
        diff = returns[1] - returns[0]
        se = float(diff.std() / math.sqrt(diff.numel())) if diff.numel() > 1 else 0.0
        c = self.config
        scalars: dict[str, float] = {}
        if c.incumbent_bias_correction and last_episode is None:
            scalars["cmaes/incumbent_bias_skipped"] = 1.0  # an episode short of the horizon
        elif c.incumbent_bias_correction:
            s0, real = last_episode
            own = engine if incumbent_engine is None else incumbent_engine
            bias = real - self.imagined_return(incumbent, s0, own)
            scalars["cmaes/incumbent_bias"] = bias
            inc_ret += bias if math.isfinite(bias) else 0.0
        keep = cand_ret - inc_ret < max(
            c.incumbent_margin * se, c.incumbent_tolerance * abs(inc_ret)
        )
        keep = keep or not math.isfinite(cand_ret)
        scalars |= {
            "cmaes/incumbent_return": inc_ret,
            "cmaes/candidate_return": cand_ret,
            "cmaes/incumbent_diff_se": se,
            "cmaes/kept_incumbent": float(keep),
        }
        return (incumbent if keep else candidate).to(torch.float64), scalars

    def select_restart(
        self,
        pools: list[list[Tensor]],
        engine: RolloutEngine,
        sample_starts: StartSampler | None = None,
    ) -> tuple[Tensor, dict[str, float]]:
        """The best of the searches' vectors, judged like :meth:`incumbent_check` on one fresh
        draw: ``pools[0]`` is the warm-started search's, then one per restart
        (``config.restarts``); each lists the search's reported vector first, then its earlier
        distribution means (``config.cmaes.snapshots``). Ties go to the earliest listed, the
        warm-started search's reported vector first.

        ``sample_starts``: where the judge's start states come from (None: the construction
        one). With ``config.snapshot_particles``, a first round on that many particles (its own
        fresh draw) keeps each search's best vector, and the judge then compares those alone on
        ``eval_particles`` (a single search: its first round decides); the returns in the
        scalars are the deciding round's."""
        screen = self.config.snapshot_particles
        snapshots = any(len(p) > 1 for p in pools)
        screened = screen is not None and snapshots
        picks = [0] * len(pools)  # per search: the index of the vector it enters the judge with
        if screened:
            flat = [t for pool in pools for t in pool]
            rets = self.judge(flat, engine, screen, sample_starts).mean(-1)
            start = 0
            for k, pool in enumerate(pools):
                r = torch.nan_to_num(rets[start : start + len(pool)], nan=-math.inf)
                picks[k] = int(r.argmax())  # the first maximum: the reported vector wins ties
                start += len(pool)
            if len(pools) == 1:
                theta = pools[0][picks[0]].to(torch.float64)
                return theta, {
                    "cmaes/warm_search_return": float(rets[0]),
                    "cmaes/took_restart": 0.0,
                    "cmaes/took_snapshot": float(picks[0] != 0),
                }
            pools = [[pool[j]] for pool, j in zip(pools, picks)]
        flat = [t for pool in pools for t in pool]
        rets = self.judge(flat, engine, None, sample_starts).mean(-1).tolist()
        finite = [r if math.isfinite(r) else -math.inf for r in rets]
        i = int(np.argmax(finite))  # the first maximum: the warm start wins ties
        firsts = np.cumsum([0] + [len(p) for p in pools[:-1]]).tolist()  # reported vectors
        n_warm = len(pools[0])
        scalars = {"cmaes/warm_search_return": rets[0], "cmaes/took_restart": float(i >= n_warm)}
        if len(pools) > 1:
            scalars["cmaes/best_restart_return"] = max(finite[n_warm:])
        if snapshots:  # screened: one vector per search here, picks[i] the winner's index
            scalars["cmaes/took_snapshot"] = float(picks[i] != 0 if screened else i not in firsts)
        return flat[i].to(torch.float64), scalars

    def horizon_returns(
        self, theta: Tensor, ep: Episode, engine: RolloutEngine
    ) -> dict[str, float]:
        """The chosen policy's imagined return over ``engine``'s H from the real episode's
        start state, and the real episode's discounted return over its first H steps (the
        dashboards' ``rollout/imagined_return_H`` and ``rollout/real_return_H``)."""
        T = min(engine.horizon, ep.steps)
        real = float(np.sum(ep.rewards[:T] * self.config.gamma ** np.arange(T)))
        imagined = self.imagined_return(theta, torch.as_tensor(ep.observations[0]), engine)
        return {"rollout/imagined_return_H": imagined, "rollout/real_return_H": real}

    def imagined_return(self, theta: Tensor, s0: Tensor, engine: RolloutEngine) -> float:
        """Mean imagined return of one policy from the start state ``s0 (S,)``."""
        P = self.config.eval_particles
        noise = engine.draw_noise(P, self.generator)
        starts = s0.reshape(1, -1).expand(P, -1).to(torch.float64)
        return float(engine.evaluate(theta.reshape(1, -1), starts, noise).returns[0])


@dataclass
class SearchJob:
    """One CMA-ES search of an epoch and every stream it draws from (picklable, so that it
    can run in a worker process)."""

    x0: np.ndarray  # (n,) its start: the previous policy, or fresh weights for a restart
    trainer: CMAESTrainer  # its own (CMAESTrainer.spawn: its own RandomState)
    torch_seed: int  # its own generator of start states, rollout noise and continued slots
    config: BPSConfig
    sample_starts: StartSampler
    episode_steps: int | None
    fixed: tuple[Tensor, RolloutNoise] | None  # config.fitness_draws = "search": shared draws
    float64: bool  # the engine's float64 fallback as the epoch's searches start


@dataclass
class SearchOutcome:
    """What one :class:`SearchJob` returns."""

    result: CMAESResult
    reruns: int  # generations computed again in float64
    continued_steps: float  # ContinuedStarts.mean_steps at its end (0 without)
    entries: list[dict[str, Any]]  # its generations' callback entries, in order
    called_back: bool  # the entries went to a callback as they came
    float64: bool  # the engine ran in float64 at its end


def _float64(engine: Any) -> bool:
    """Whether ``engine`` computes its rollouts in float64 after a float32 history was not
    trusted (``RolloutEngine.evaluate``; False for an engine without that fallback)."""
    return bool(getattr(engine, "_float64_fallback", False))


def search_jobs(
    search: PolicySearch, x0: Tensor, sampler: StartSampler, engine: RolloutEngine
) -> list[SearchJob]:
    """The epoch's searches: the warm start at ``x0`` then ``config.restarts`` from fresh
    weights. Every draw from the agent's streams happens here, in this order: the shared
    fitness draws (``fitness_draws = "search"``) and each search's torch seed from
    ``search.generator``, the restarts' fresh weights and each search's trainer
    (:meth:`CMAESTrainer.spawn`) from the trainer's RNG. A search then draws only from its own
    streams, so searches are independent of one another and of where they run."""
    c = search.config
    fixed = None
    if c.fitness_draws == "search":
        fixed = (
            sampler(c.particles, search.generator),
            engine.draw_noise(c.particles, search.generator),
        )
    start = x0.detach().cpu().numpy().astype(np.float64)
    starts = [start] + [search.cmaes.random_start(start.shape[0]) for _ in range(c.restarts)]
    return [
        SearchJob(
            x0=x,
            trainer=search.cmaes.spawn(),
            torch_seed=int(torch.randint(2**62, (1,), generator=search.generator)),
            config=c,
            sample_starts=sampler,
            episode_steps=search.episode_steps,
            fixed=fixed,
            float64=_float64(engine),
        )
        for x in starts
    ]


def _run_jobs(
    jobs: list[SearchJob],
    engine: RolloutEngine,
    callback: Callable[[dict[str, Any]], None] | None,
) -> list[SearchOutcome]:
    """The jobs' outcomes in order: side by side where ``engine`` is shared and there are
    several (the generation entries of those run elsewhere reach ``callback`` after their
    round), else one after the other here (a single search splits its generations)."""
    if isinstance(engine, SharedEngine) and len(jobs) > 1:
        try:
            check_shareable(engine.device, jobs)
        except ValueError:  # e.g. a lambda start_state_fn: the same results, in this process
            return [run_search(engine.engine, job, callback) for job in jobs]
        outcomes = engine.map(run_search, jobs, callback)
        if callback is not None:
            for o in outcomes:
                for entry in [] if o.called_back else o.entries:
                    callback(entry)
        return outcomes
    return [run_search(engine, job, callback) for job in jobs]


def run_search(
    engine: RolloutEngine,
    job: SearchJob,
    callback: Callable[[dict[str, Any]], None] | None = None,
) -> SearchOutcome:
    """One CMA-ES search (``job.trainer``'s generations) on ``engine``, the
    fitness the mean imagined return (thesis eq. 3.3) over ``config.particles`` particles,
    on common random numbers within each generation, with continued particles where
    ``config.continued_starts`` > 0."""
    c = job.config
    if _float64(engine) != job.float64:  # as the epoch's searches started
        engine._float64_fallback = job.float64
    generator = torch.Generator().manual_seed(job.torch_seed)
    sample = job.sample_starts
    chain = None
    if c.continued_starts > 0:
        chain = ContinuedStarts(c.continued_particles, engine.horizon, job.episode_steps, generator)
    reruns = [0]

    def fitness(thetas: Tensor) -> Tensor:
        if job.fixed is not None:
            s0, noise = job.fixed
        elif chain is not None:
            s0 = chain.starts(sample, c.particles)
            noise = engine.draw_noise(c.particles, generator)
        else:
            s0 = sample(c.particles, generator)
            noise = engine.draw_noise(c.particles, generator)
        weights = None
        if chain is not None and c.continued_weights == "discount":
            weights = chain.weights(c.particles, c.gamma)  # before advance moves on
        res = engine.evaluate(thetas.to(engine.device), s0, noise)
        reruns[0] += res.float64_rerun
        returns = res.returns.to(torch.float64)
        if weights is not None:
            w = weights.to(res.particle_returns.device)
            returns = (res.particle_returns.to(torch.float64) * w).sum(-1) / w.sum()
        if chain is not None:  # the best candidate's particles go on from here
            best = int(torch.nan_to_num(returns, nan=-math.inf).argmax())
            chain.advance(res.end_states[best].cpu(), res.alive[best].cpu())
        return returns

    entries: list[dict[str, Any]] = []

    def record(entry: dict[str, Any]) -> None:
        entries.append(entry)
        if callback is not None:
            callback(entry)

    result = job.trainer.optimize(fitness, job.x0, callback=record)
    return SearchOutcome(
        result=result,
        reruns=reruns[0],
        continued_steps=chain.mean_steps if chain is not None else 0.0,
        entries=entries,
        called_back=callback is not None,
        float64=_float64(engine),
    )
