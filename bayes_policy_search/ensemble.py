"""Imagined rollouts over E random-feature draws of the same fitted models.

A BLR model on D random Fourier features is one Monte Carlo approximation of its GP. Its
posterior is confident wherever the D fixed features are pinned by the data, which, with D
about as small as the data are wide (D = 50 on Pendulum), is almost everywhere, far from the
data too ("variance starvation", Wang et al., AISTATS 2018): a policy search on it can exploit
errors the model is confident about (docs/findings.md, "after two episodes the models misjudge
a policy that works"). E draws of the features with the same hyperparameters, each fitted on
the same data, agree where the data pin the function down and disagree off it, as the GP
would. ``BPSConfig.feature_draws = E`` deals the P particles of every imagined rollout
round-robin over E engines, one per draw (particle p on draw p mod E), so the imagined
return averages over the draws as it averages over the posterior. Not in the thesis.

Every particle keeps its own belief (thesis eq. 3.3) in its draw's feature basis; the belief
embedding's random projections are shared by the draws and applied to each particle's own
belief, while a real episode's belief (``predict``) is the first draw's.
"""

from __future__ import annotations

import torch
from torch import Tensor

from bayes_policy_search.rollout import RolloutEngine, RolloutNoise, RolloutResult


def deal(num_particles: int, draws: int) -> list[Tensor]:
    """The particle indices of each draw: ``arange(k, P, E)`` for ``k < E``."""
    return [torch.arange(k, num_particles, draws) for k in range(draws)]


class EnsembleEngine:
    """The :class:`RolloutEngine` interface over ``engines``, one per feature draw (the same
    policy, horizon and noise layout): particle ``p`` of every call runs on engine
    ``p mod E``; the results are put back in particle order.

    Raises:
        ValueError: no engines, or engines whose horizons or noise layouts differ.
    """

    def __init__(self, engines: list[RolloutEngine]) -> None:
        if not engines:
            raise ValueError("EnsembleEngine needs at least one engine")
        first = engines[0]
        for e in engines[1:]:
            if e.horizon != first.horizon or e.policy is not first.policy:
                raise ValueError("the engines of an ensemble must share the policy and horizon")
        self.engines = list(engines)

    @property
    def num_draws(self) -> int:
        return len(self.engines)

    def __getattr__(self, name: str):
        if name == "engines":  # not yet set (unpickling): no recursion
            raise AttributeError(name)
        return getattr(self.engines[0], name)

    @property
    def _float64_fallback(self) -> bool:
        return any(e._float64_fallback for e in self.engines)

    @_float64_fallback.setter
    def _float64_fallback(self, value: bool) -> None:
        for e in self.engines:
            e._float64_fallback = bool(value)

    def draw_noise(self, num_particles: int, generator: torch.Generator) -> RolloutNoise:
        """As :meth:`RolloutEngine.draw_noise` (every draw has the same layout)."""
        return self.engines[0].draw_noise(num_particles, generator)

    @torch.no_grad()
    def evaluate(
        self,
        thetas: Tensor,
        start_states: Tensor,
        noise: RolloutNoise,
        *,
        record: bool = False,
    ) -> RolloutResult:
        """As :meth:`RolloutEngine.evaluate`, each draw running its own particles."""
        P, E = start_states.shape[0], len(self.engines)
        if P < E:
            raise ValueError(
                f"{P} particles cannot be dealt over {E} feature draws: use at least "
                f"feature_draws particles (config.particles, config.eval_particles)"
            )
        parts = []
        for engine, idx in zip(self.engines, deal(P, E)):
            sub = RolloutNoise(
                noise.dynamics[:, :, idx],
                None if noise.reward is None else noise.reward[:, :, idx],
                None if noise.terminal is None else noise.terminal[idx],
            )
            parts.append(engine.evaluate(thetas, start_states[idx], sub, record=record))
        if any(p.float64_rerun for p in parts) and not all(p.float64_rerun for p in parts):
            self._float64_fallback = True  # float64 for every draw, as one engine would be
            return self.evaluate(thetas, start_states, noise, record=record)
        order = torch.cat(deal(P, E)).argsort()

        def gather(name: str) -> Tensor | None:
            values = [getattr(p, name) for p in parts]
            if values[0] is None:
                return None
            return torch.cat(values, 1)[:, order.to(values[0].device)]

        particle_returns = gather("particle_returns")
        assert particle_returns is not None
        return RolloutResult(
            particle_returns.mean(-1),
            particle_returns,
            states=gather("states"),
            actions=gather("actions"),
            rewards=gather("rewards"),
            end_states=gather("end_states"),
            alive=gather("alive"),
            float64_rerun=parts[0].float64_rerun,
        )
