"""Continued particles (config.continued_starts): which states continue, and how the search
feeds them from one generation to the next."""

from __future__ import annotations

from types import SimpleNamespace

import pytest
import torch

from agents import BayesPolicySearchAgent
from bayes_policy_search import BPSConfig
from bayes_policy_search.continued_starts import ContinuedStarts
from bayes_policy_search.optim.cmaes import CMAESConfig, CMAESTrainer
from bayes_policy_search.search import PolicySearch

f64 = torch.float64


def _fresh(P: int, generator: torch.Generator) -> torch.Tensor:
    return torch.full((P, 2), -1.0, dtype=f64)  # every fresh draw is (-1, -1)


def _reference_advance(prev_steps, end, alive, num, H, limit, fresh_order):
    """Slow and obvious: continued slots that may go on stay (in order), then fresh particles
    in the given order fill what is left."""
    P, k = end.shape[0], len(prev_steps)
    chosen = []

    def may_go_on(i, steps):
        fits = limit is None or steps + H <= limit
        return bool(alive[i]) and bool(torch.isfinite(end[i]).all()) and fits

    chosen = []
    for j in range(k):
        i = P - k + j
        if may_go_on(i, prev_steps[j] + H):
            chosen.append((i, prev_steps[j] + H))
    for i in fresh_order:
        if len(chosen) < num and may_go_on(i, H):
            chosen.append((i, H))
    return chosen[:num]


@pytest.mark.parametrize("limit", [None, 12, 30])
def test_advance_keeps_continued_particles_that_may_go_on_and_refills_from_fresh_ones(limit):
    H, num, P = 5, 3, 7
    chain = ContinuedStarts(num, H, limit, torch.Generator().manual_seed(0))
    end = torch.arange(P * 2, dtype=f64).reshape(P, 2)
    chain.advance(end, torch.ones(P, dtype=torch.bool))  # the first generation: all fresh
    assert len(chain.states) == num and chain.steps.tolist() == [H] * num
    first = {tuple(r) for r in chain.states.tolist()}
    assert first <= {tuple(r) for r in end.tolist()} and len(first) == num  # no repeats
    prev = chain.steps.tolist()
    end2 = torch.arange(P * 2, dtype=f64).reshape(P, 2) + 100.0
    end2[5, 0] = float("nan")  # a continued particle that left the finite states
    alive = torch.tensor([True, False, True, True, True, True, True])
    g = chain.generator.get_state()
    chain.advance(end2, alive)
    order = torch.randperm(
        sum(1 for i in range(P - num) if alive[i]), generator=torch.Generator().set_state(g)
    ).tolist()
    fresh_ok = [i for i in range(P - num) if alive[i]]
    want = _reference_advance(prev, end2, alive, num, H, limit, [fresh_ok[j] for j in order])
    assert chain.states.tolist() == [end2[i].tolist() for i, _ in want]
    assert chain.steps.tolist() == [s for _, s in want]
    if limit == 12:  # 10 + 5 steps would pass 12: the continued ones stop, fresh ones refill
        assert chain.steps.tolist() == [H] * num


def test_advance_with_nothing_to_continue_leaves_only_fresh_draws():
    chain = ContinuedStarts(2, 5, None, torch.Generator().manual_seed(0))
    chain.advance(torch.zeros(4, 2, dtype=f64), torch.zeros(4, dtype=torch.bool))
    assert chain.states is None and chain.mean_steps == 0.0
    assert torch.equal(chain.starts(_fresh, 4), _fresh(4, chain.generator))


def test_starts_puts_fresh_draws_first_and_continued_states_last():
    chain = ContinuedStarts(2, 5, None, torch.Generator().manual_seed(0))
    end = torch.tensor([[1.0, 1.0], [2.0, 2.0], [3.0, 3.0], [4.0, 4.0]], dtype=f64)
    chain.advance(end, torch.tensor([True, True, False, False]))
    s0 = chain.starts(_fresh, 4)
    assert s0.shape == (4, 2) and (s0[:2] == -1).all()
    assert sorted(s0[2:].tolist()) == [[1.0, 1.0], [2.0, 2.0]]
    assert chain.mean_steps == 5.0


class _ShiftEngine:
    """Each candidate moves every particle by its first two weights; the fitness rewards
    ending near (3, 3). Records each generation's starts, best candidate and end states."""

    device = torch.device("cpu")
    horizon = 3  # the config's H: the search takes H from the engine it is given

    def __init__(self) -> None:
        self.starts: list[torch.Tensor] = []
        self.best: list[torch.Tensor] = []  # each generation's best candidate
        self.ends: list[torch.Tensor] = []  # the best candidate's end states

    def draw_noise(self, P, generator):
        return torch.zeros(P, dtype=f64)

    def evaluate(self, thetas, s0, noise, record=False):
        assert not record  # the end states come with every evaluation
        end = s0.unsqueeze(0) + thetas[:, None, :2]  # (C, P, 2)
        particle = -((end - 3.0) ** 2).sum(-1)
        best = particle.mean(-1).argmax()
        self.starts.append(s0.clone())
        self.best.append(thetas[best].clone())
        self.ends.append(end[best].clone())
        alive = torch.ones(end.shape[:2], dtype=torch.bool)
        return SimpleNamespace(
            returns=particle.mean(-1), end_states=end, alive=alive, float64_rerun=0
        )


def test_search_continues_the_best_candidates_particles_into_the_next_generation():
    config = BPSConfig(
        particles=5, continued_starts=0.4, horizon=3, restarts=0, keep_incumbent=False,
        cmaes=CMAESConfig(popsize=6, generations=4),
    )  # fmt: skip
    search = PolicySearch(
        config, CMAESTrainer(config.cmaes, 0), torch.Generator().manual_seed(1), _fresh, 100
    )
    engine = _ShiftEngine()
    _, scalars = search.run(torch.zeros(2, dtype=f64), engine, engine, check_incumbent=False)
    assert len(engine.starts) == 4  # one evaluation per generation, no reruns
    assert (engine.starts[0] == -1).all()  # nothing to continue yet
    for g in range(1, 4):
        continued = engine.starts[g][3:]  # P - 2 fresh draws first
        assert (engine.starts[g][:3] == -1).all()
        assert all(row in engine.ends[g - 1].tolist() for row in continued.tolist())
    assert scalars["cmaes/continued_start_steps"] == 4 * 3  # 4 generations of 3 steps behind


def test_continued_starts_config_errors():
    with pytest.raises(ValueError, match=r"continued_starts must be in \[0, 1\)"):
        BPSConfig(continued_starts=1.0)
    with pytest.raises(ValueError, match="continues 0 particles"):
        BPSConfig(particles=7, continued_starts=0.05)
    with pytest.raises(ValueError, match="fitness_draws='generation'"):
        BPSConfig(continued_starts=0.2, fitness_draws="search")


@pytest.mark.parametrize(
    ("overrides", "steps"),
    [({}, 200), ({"max_episode_steps": 120}, 120), ({"action_repeat": 2}, 100)],
)
def test_the_agent_tells_the_search_the_real_episode_length(overrides, steps):
    agent = BayesPolicySearchAgent("Pendulum-v1", BPSConfig(continued_starts=0.1, **overrides))
    assert agent.search.episode_steps == steps


def test_discount_weights_are_gamma_to_the_steps_behind_each_continued_start():
    chain = ContinuedStarts(2, 5, None, torch.Generator().manual_seed(0))
    assert torch.equal(chain.weights(4, 0.9), torch.ones(4, dtype=f64))  # nothing continued yet
    chain.starts(_fresh, 4)
    end = torch.arange(8, dtype=f64).reshape(4, 2)
    chain.advance(end, torch.ones(4, dtype=torch.bool))
    chain.advance(torch.cat([end[:2], end[2:] + 100]), torch.ones(4, dtype=torch.bool))
    expected = [1.0, 1.0] + [0.9 ** int(t) for t in chain.steps]  # fresh first, then continued
    assert chain.steps.tolist() == [10, 10]
    assert chain.weights(4, 0.9).tolist() == pytest.approx(expected)


class _RecordingTrainer:
    """Calls the fitness on the same candidates ``generations`` times; records what it got."""

    def __init__(self, thetas: torch.Tensor, generations: int) -> None:
        self.thetas, self.generations, self.seen = thetas, generations, []

    def spawn(self):  # the epoch's one search records here
        return self

    def optimize(self, fitness_fn, x0, callback=None):
        for _ in range(self.generations):
            self.seen.append(fitness_fn(self.thetas.clone()))
        best = int(self.seen[-1].argmax())
        history = [{"mean": float(self.seen[-1].mean()), "sigma": 1.0, "n_nonfinite": 0}]
        theta = self.thetas[best].numpy()
        return SimpleNamespace(
            theta=theta, best_fitness=float(self.seen[-1][best]), snapshots=[theta],
            history=history,
        )  # fmt: skip


class _ParticleEngine(_ShiftEngine):
    """_ShiftEngine whose particles' returns differ, so the weights change the fitness."""

    def evaluate(self, thetas, s0, noise, record=False):
        res = super().evaluate(thetas, s0, noise, record)
        end = s0.unsqueeze(0) + thetas[:, None, :2]
        res.particle_returns = -((end - 3.0) ** 2).sum(-1)
        return res


@pytest.mark.parametrize("weights", ["equal", "discount"])
def test_the_fitness_weights_continued_particles_by_the_discount_of_their_start(weights):
    config = BPSConfig(
        particles=5, continued_starts=0.4, horizon=3, restarts=0, keep_incumbent=False,
        gamma=0.9, continued_weights=weights,
    )  # fmt: skip
    thetas = torch.tensor([[1.0, 0.5], [2.0, 2.0], [0.0, 3.0]], dtype=f64)
    trainer = _RecordingTrainer(thetas, 3)
    search = PolicySearch(config, trainer, torch.Generator().manual_seed(1), _fresh, 100)
    engine = _ParticleEngine()
    search.run(torch.zeros(2, dtype=f64), engine, engine, check_incumbent=False)
    for g, seen in enumerate(trainer.seen):  # slow and obvious: particle by particle
        s0 = engine.starts[g]
        steps = [0, 0, 0, 3 * g, 3 * g] if g else [0] * 5  # 3 fresh, then 2 continued
        expected = []
        for theta in thetas:
            total = weight_sum = 0.0
            for p in range(len(s0)):
                r = -float(((s0[p] + theta[:2] - 3.0) ** 2).sum())
                w = 0.9 ** steps[p] if weights == "discount" else 1.0
                total, weight_sum = total + w * r, weight_sum + w
            expected.append(total / weight_sum)
        assert seen.tolist() == pytest.approx(expected)


def test_continued_weights_needs_continued_particles():
    with pytest.raises(ValueError, match="continued_starts=0 turns off"):
        BPSConfig(continued_weights="discount")
