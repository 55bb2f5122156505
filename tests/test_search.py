"""PolicySearch: when the fitness's start states and noise are drawn (config.fitness_draws),
and each search's own streams."""

from __future__ import annotations

from types import SimpleNamespace

import pytest
import torch

from bayes_policy_search import BPSConfig
from bayes_policy_search.optim.cmaes import CMAESConfig, CMAESTrainer
from bayes_policy_search.search import PolicySearch, run_search, search_jobs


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
        particles = returns.unsqueeze(-1).repeat(1, s0.shape[0])  # (C, P), for the judge
        return SimpleNamespace(returns=returns, particle_returns=particles, float64_rerun=0)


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


def _two_searches() -> tuple[PolicySearch, _RecordingEngine]:
    config = BPSConfig(
        particles=4, restarts=1, keep_incumbent=False, cmaes=CMAESConfig(popsize=6, generations=3)
    )

    def starts(P: int, generator: torch.Generator) -> torch.Tensor:
        return torch.randn(P, 2, generator=generator, dtype=torch.float64)

    search = PolicySearch(
        config, CMAESTrainer(config.cmaes, 0), torch.Generator().manual_seed(1), starts
    )
    return search, _RecordingEngine()


def test_each_search_draws_from_its_own_streams():
    """The restart run alone, from its job, sees what it sees after the warm search: where
    (and after what) a search runs does not change it, so searches can run side by side."""
    search, engine = _two_searches()
    search.run(torch.zeros(2, dtype=torch.float64), engine, engine, check_incumbent=False)
    assert len(engine.starts) == 6 + 1  # two searches of 3 generations, then the judge
    again, alone = _two_searches()
    jobs = search_jobs(again, torch.zeros(2, dtype=torch.float64), again.sample_starts, alone)
    assert len(jobs) == 2 and jobs[0].torch_seed != jobs[1].torch_seed
    run_search(alone, jobs[1])
    for seen, expected in zip(alone.starts, engine.starts[3:6], strict=True):
        assert torch.equal(seen, expected)


class _FallbackEngine(_RecordingEngine):
    """Falls back to float64 in its second evaluation of every search, recording the
    precision each evaluation started in."""

    _float64_fallback = False

    def __init__(self) -> None:
        super().__init__()
        self.precisions: list[bool] = []

    def evaluate(self, thetas, s0, noise):
        self.precisions.append(self._float64_fallback)
        if len(self.precisions) % 3 == 2:
            self._float64_fallback = True
        return super().evaluate(thetas, s0, noise)


def test_each_search_starts_at_the_epochs_precision_and_a_fallback_holds_after():
    """As where the searches run side by side: the restart starts in float32 although the
    warm search fell back, and the judge after both runs in float64."""
    search, _ = _two_searches()
    engine = _FallbackEngine()
    search.run(torch.zeros(2, dtype=torch.float64), engine, engine, check_incumbent=False)
    assert engine.precisions == [False, False, True, False, False, True, True]


def test_the_epochs_sampler_feeds_the_searches_the_judge_and_the_check():
    """A sampler given to run() is the one every draw of that epoch uses, not the
    construction one."""
    search, engine = _two_searches()
    search.config = search.config.replace(keep_incumbent=True)

    def epoch(P: int, generator: torch.Generator) -> torch.Tensor:
        return torch.full((P, 2), 7.0, dtype=torch.float64)

    search.run(
        torch.zeros(2, dtype=torch.float64), engine, engine, check_incumbent=True,
        sample_starts=epoch,
    )  # fmt: skip
    assert len(engine.starts) == 6 + 1 + 1  # two searches of 3 generations, judge, check
    assert all(bool((s == 7.0).all()) for s in engine.starts)
