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
from typing import Any

import numpy as np
import torch
from torch import Tensor

from bayes_policy_search.config import BPSConfig
from bayes_policy_search.continued_starts import ContinuedStarts
from bayes_policy_search.evaluation import Episode
from bayes_policy_search.optim.cmaes import CMAESResult, CMAESTrainer
from bayes_policy_search.rollout import RolloutEngine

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
    ) -> tuple[Tensor, dict[str, float]]:
        """CMA-ES from ``x0 (n,)`` (warm start) plus ``config.restarts`` searches from fresh
        weights on ``engine`` (whose ``horizon`` is this epoch's H), the best judged on
        ``judge_engine``; then, with ``check_incumbent``, the
        check against ``x0`` (run on ``incumbent_engine`` where given, and given
        ``last_episode``: see :meth:`incumbent_check`). Returns the chosen ``(n,)`` vector and
        ``cmaes/*`` scalars."""
        c = self.config
        reruns = [0]
        fixed = None
        if c.fitness_draws == "search":
            fixed = (
                self.sample_starts(c.particles, self.generator),
                engine.draw_noise(c.particles, self.generator),
            )

        chains: list[ContinuedStarts] = []

        def new_fitness() -> Callable[[Tensor], Tensor]:
            """The fitness of one CMA-ES search (its own continued particles, if any)."""
            chain = None
            if c.continued_starts > 0:
                chain = ContinuedStarts(
                    c.continued_particles, engine.horizon, self.episode_steps, self.generator
                )
                chains.append(chain)

            def fitness(thetas: Tensor) -> Tensor:
                if fixed is not None:
                    s0, noise = fixed
                elif chain is not None:
                    s0 = chain.starts(self.sample_starts, c.particles)
                    noise = engine.draw_noise(c.particles, self.generator)
                else:
                    s0 = self.sample_starts(c.particles, self.generator)
                    noise = engine.draw_noise(c.particles, self.generator)
                weights = None
                if chain is not None and c.continued_weights == "discount":
                    weights = chain.weights(c.particles, c.gamma)  # before advance moves on
                thetas = thetas.to(engine.device)
                res = engine.evaluate(thetas, s0, noise)
                reruns[0] += res.float64_rerun
                returns = res.returns.to(torch.float64)
                if weights is not None:
                    w = weights.to(res.particle_returns.device)
                    returns = (res.particle_returns.to(torch.float64) * w).sum(-1) / w.sum()
                if chain is not None:  # the best candidate's particles go on from here
                    best = int(torch.nan_to_num(returns, nan=-math.inf).argmax())
                    chain.advance(res.end_states[best].cpu(), res.alive[best].cpu())
                return returns

            return fitness

        start = x0.detach().cpu().numpy()
        result = self.cmaes.optimize(new_fitness(), start, callback=on_generation)
        pools = [_judged_vectors(result)]  # per search: its reported vector, then earlier means
        for _ in range(c.restarts):
            r = self.cmaes.optimize(
                new_fitness(), self.cmaes.random_start(start.shape[0]), callback=on_generation
            )
            pools.append(_judged_vectors(r))
            if r.best_fitness > result.best_fitness:
                result = r  # the logged fitness scalars follow the best search
        theta = pools[0][0]
        scalars: dict[str, float] = {}
        if sum(len(p) for p in pools) > 1:
            theta, check = self.select_restart(pools, judge_engine)
            scalars.update(check)
        if check_incumbent:
            theta, check = self.incumbent_check(
                x0.to(torch.float64), theta, judge_engine, incumbent_engine, last_episode
            )
            scalars.update(check)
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
        if chains:  # imagined steps behind the warm search's continued particles at its end
            scalars["cmaes/continued_start_steps"] = chains[0].mean_steps
        return theta, scalars

    def judge(
        self, thetas: list[Tensor], engine: RolloutEngine, particles: int | None = None
    ) -> Tensor:
        """Imagined returns ``(len(thetas), P)`` of flat policies on one fresh draw of start
        states and noise, ``P = particles`` (None: ``config.eval_particles``)."""
        P = self.config.eval_particles if particles is None else particles
        s0 = self.sample_starts(P, self.generator)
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
    ) -> tuple[Tensor, dict[str, float]]:
        """The better of two flat policies (``config.keep_incumbent``). Ties go to the
        candidate; with ``config.incumbent_margin`` > 0 it must win by that many standard
        errors of the particle-wise difference (both run on the same starts and noise), with
        ``config.incumbent_tolerance`` > 0 by that fraction of ``|incumbent return|``. With
        ``incumbent_engine`` the incumbent runs there (its belief input on the fit it was
        chosen under, ``config.incumbent_own_fit``), on the same starts and noise.

        ``last_episode``: the incumbent's own last real episode as ``(start state, real
        return over the check's horizon)`` (``WorldModel.last_episode_return``). With
        ``config.incumbent_bias_correction`` the incumbent's imagined return is corrected by
        the models' error on that episode, ``real - imagined from its start``, before the
        comparison: where the models underrate a policy that worked, a candidate they rate
        alike no longer replaces it."""
        if incumbent_engine is None:
            returns = self.judge([incumbent, candidate], engine)  # (2, P)
        else:
            P = self.config.eval_particles
            s0 = self.sample_starts(P, self.generator)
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
        self, pools: list[list[Tensor]], engine: RolloutEngine
    ) -> tuple[Tensor, dict[str, float]]:
        """The best of the searches' vectors, judged like :meth:`incumbent_check` on one fresh
        draw: ``pools[0]`` is the warm-started search's, then one per restart
        (``config.restarts``); each lists the search's reported vector first, then its earlier
        distribution means (``config.cmaes.snapshots``). Ties go to the earliest listed, the
        warm-started search's reported vector first.

        With ``config.snapshot_particles``, a first round on that many particles (its own fresh
        draw) keeps each search's best vector, and the judge then compares those alone on
        ``eval_particles`` (a single search: its first round decides); the returns in the
        scalars are the deciding round's."""
        screen = self.config.snapshot_particles
        snapshots = any(len(p) > 1 for p in pools)
        screened = screen is not None and snapshots
        picks = [0] * len(pools)  # per search: the index of the vector it enters the judge with
        if screened:
            rets = self.judge([t for pool in pools for t in pool], engine, screen).mean(-1)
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
        rets = self.judge(flat, engine).mean(-1).tolist()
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
