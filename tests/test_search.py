"""PolicySearch: when the fitness's start states and noise are drawn (config.fitness_draws)."""

from __future__ import annotations

from types import SimpleNamespace

import pytest
import torch

from bayes_policy_search import BPSConfig
from bayes_policy_search.optim.cmaes import CMAESConfig, CMAESTrainer
from bayes_policy_search.search import PolicySearch


class _RecordingEngine:
    """Scores a flat policy by how close it is to the mean of the start states it is given,
    and records the starts of every call."""

    device = torch.device("cpu")

    def __init__(self) -> None:
        self.starts: list[torch.Tensor] = []

    def draw_noise(self, P: int, generator: torch.Generator) -> torch.Tensor:
        return torch.randn(P, 3, generator=generator, dtype=torch.float64)

    def evaluate(self, thetas, s0, noise):
        self.starts.append(s0.clone())
        target = s0.mean(0)[: thetas.shape[1]] + noise.mean()
        returns = -((thetas - target) ** 2).sum(-1)
        return SimpleNamespace(returns=returns, float64_rerun=0)


def _search(draws: str) -> _RecordingEngine:
    config = BPSConfig(
        particles=4, fitness_draws=draws, restarts=0, keep_incumbent=False,
        cmaes=CMAESConfig(popsize=6, generations=5),
    )  # fmt: skip

    def starts(P: int, generator: torch.Generator) -> torch.Tensor:
        return torch.randn(P, 2, generator=generator, dtype=torch.float64)

    search = PolicySearch(
        config, CMAESTrainer(config.cmaes, 0), torch.Generator().manual_seed(1), starts
    )
    engine = _RecordingEngine()
    search.run(torch.zeros(2, dtype=torch.float64), engine, engine, check_incumbent=False)
    return engine


@pytest.mark.parametrize("draws", ["generation", "search"])
def test_fitness_draws_once_per_generation_or_once_per_search(draws):
    engine = _search(draws)
    assert len(engine.starts) == 5  # one evaluation per generation
    distinct = {tuple(s.reshape(-1).tolist()) for s in engine.starts}
    assert len(distinct) == (5 if draws == "generation" else 1)


def test_unknown_fitness_draws_is_an_error():
    with pytest.raises(ValueError, match="fitness_draws must be one of"):
        BPSConfig(fitness_draws="episode")
