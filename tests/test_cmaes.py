from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from bayes_policy_search.optim import CMAESConfig, CMAESResult, CMAESTrainer

N = 6
TARGET = np.linspace(-1.5, 2.0, N)


def sphere(thetas: torch.Tensor) -> torch.Tensor:
    assert thetas.dtype == torch.float64 and thetas.ndim == 2
    return -((thetas - torch.from_numpy(TARGET)) ** 2).sum(dim=1)


def assert_same(a: CMAESResult, b: CMAESResult) -> None:
    np.testing.assert_array_equal(a.theta, b.theta)
    np.testing.assert_array_equal(a.best_theta, b.best_theta)
    assert a.best_fitness == b.best_fitness
    assert a.history == b.history


def test_config_validation():
    for kwargs, arg in [
        ({"sigma0": 0.0}, "sigma0"),
        ({"popsize": 2}, "popsize"),
        ({"generations": 0}, "generations"),
        ({"report": "last"}, "report"),
    ]:
        with pytest.raises(ValueError, match=arg):
            CMAESConfig(**kwargs)


@pytest.mark.parametrize("report", ["mean", "best"])
def test_minimises_sphere(report: str):
    trainer = CMAESTrainer(
        CMAESConfig(sigma0=1.0, popsize=10, generations=120, report=report), seed=0
    )
    seen: list[dict] = []
    res = trainer.optimize(sphere, np.zeros(N), callback=seen.append)
    assert np.abs(res.theta - TARGET).max() < 1e-3
    assert res.best_fitness > -1e-6
    assert len(res.history) == 120
    assert [{k: v for k, v in e.items() if k != "fitness"} for e in seen] == res.history
    assert all(e["fitness"].shape == (10,) and e["best"] == e["fitness"].max() for e in seen)
    assert set(res.history[0]) == {"generation", "best", "mean", "sigma", "n_nonfinite"}
    assert res.best_fitness == max(h["best"] for h in res.history)
    assert res.best_fitness == pytest.approx(float(sphere(torch.from_numpy(res.best_theta)[None])))
    if report == "best":
        np.testing.assert_array_equal(res.theta, res.best_theta)


def test_snapshots_are_the_means_after_their_generations():
    """The slow, obvious version: rerun the same search for each snapshot's generation count
    (same seed, same draws) and take its final mean."""
    cfg = CMAESConfig(sigma0=1.0, popsize=6, generations=10, snapshots=4)
    res = CMAESTrainer(cfg, seed=5).optimize(sphere, np.zeros(N))
    assert len(res.snapshots) == 4
    for snap, gens in zip(res.snapshots, [2, 5, 8, 10]):  # round(j 10 / 4), then the last
        short = dataclasses.replace(cfg, generations=gens, snapshots=1)
        again = CMAESTrainer(short, seed=5).optimize(sphere, np.zeros(N))
        np.testing.assert_array_equal(snap, again.theta)
    np.testing.assert_array_equal(res.snapshots[-1], res.theta)
    one = CMAESTrainer(dataclasses.replace(cfg, snapshots=1), seed=5).optimize(sphere, np.zeros(N))
    assert len(one.snapshots) == 1 and np.array_equal(one.theta, res.theta)  # draws unchanged
    for bad in (0, 11):
        with pytest.raises(ValueError, match="snapshots"):
            CMAESConfig(generations=10, snapshots=bad)


def test_reproducible_and_successive_calls_differ():
    cfg = CMAESConfig(popsize=6, generations=5)
    a, b = CMAESTrainer(cfg, seed=3), CMAESTrainer(cfg, seed=3)
    x0 = torch.zeros(N, dtype=torch.float64)
    a1, b1 = a.optimize(sphere, x0), b.optimize(sphere, x0)
    assert_same(a1, b1)
    a2, b2 = a.optimize(sphere, x0), b.optimize(sphere, x0)
    assert_same(a2, b2)
    assert not np.array_equal(a1.theta, a2.theta)  # RNG continues between calls
    c1 = CMAESTrainer(cfg, seed=4).optimize(sphere, x0)
    assert not np.array_equal(a1.theta, c1.theta)


def test_no_global_rng_change_and_no_files(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    state = np.random.get_state()  # noqa: NPY002 (the global RNG is the subject)
    torch_state = torch.random.get_rng_state()
    for popsize in (3, 5, 16):  # cma mirrors (global-RNG draws) by default when popsize < 6
        CMAESTrainer(CMAESConfig(popsize=popsize, generations=3), seed=0).optimize(
            sphere, np.ones(N)
        )
    after = np.random.get_state()  # noqa: NPY002
    assert state[0] == after[0] and all(x == y for x, y in zip(state[2:], after[2:]))
    np.testing.assert_array_equal(state[1], after[1])
    assert torch.equal(torch_state, torch.random.get_rng_state())
    assert list(tmp_path.iterdir()) == []  # no outcmaes/


def test_nonfinite_fitness_ranked_last():
    calls = []

    def some_nan(thetas: torch.Tensor) -> torch.Tensor:
        f = sphere(thetas)
        f[0], f[1] = float("nan"), float("inf")
        calls.append(f.clone())
        return f

    res = CMAESTrainer(CMAESConfig(sigma0=1.0, popsize=8, generations=40), seed=0).optimize(
        some_nan, np.zeros(N)
    )
    assert len(res.history) == 40
    assert all(h["n_nonfinite"] == 2 for h in res.history)
    assert all(math.isfinite(h["best"]) and math.isfinite(h["mean"]) for h in res.history)
    assert math.isfinite(res.best_fitness) and np.isfinite(res.theta).all()
    assert np.abs(res.theta - TARGET).max() < 0.5  # still optimises on the finite candidates


def test_all_nonfinite_raises():
    def all_nan(thetas: torch.Tensor) -> torch.Tensor:
        return torch.full((thetas.shape[0],), float("nan"), dtype=torch.float64)

    trainer = CMAESTrainer(CMAESConfig(popsize=4, generations=3), seed=0)
    with pytest.raises(FloatingPointError, match=r"generation 0.*NaN/inf.*every"):
        trainer.optimize(all_nan, np.zeros(N))


def test_fitness_shape_checked():
    trainer = CMAESTrainer(CMAESConfig(popsize=4, generations=2), seed=0)
    with pytest.raises(ValueError, match=r"fitness_fn: expected an output of shape \(4,\)"):
        trainer.optimize(lambda t: sphere(t)[:, None], np.zeros(N))
    with pytest.raises(ValueError, match="x0"):
        trainer.optimize(sphere, np.zeros((2, N)))


def test_flat_fitness_runs_all_generations():
    seen = []
    trainer = CMAESTrainer(CMAESConfig(popsize=5, generations=25), seed=1)
    res = trainer.optimize(
        lambda t: torch.zeros(t.shape[0], dtype=torch.float64), np.zeros(N), callback=seen.append
    )
    assert [h["generation"] for h in res.history] == list(range(25))
    assert len(seen) == 25 and all(h["best"] == 0.0 for h in res.history)
    assert np.isfinite(res.theta).all()


def test_state_dict_round_trip():
    cfg = CMAESConfig(popsize=6, generations=4)
    a = CMAESTrainer(cfg, seed=7)
    a.optimize(sphere, np.zeros(N))
    sd = a.state_dict()
    assert isinstance(sd["rng"]["key"], list) and isinstance(sd["rng"]["key"][0], int)
    expected = a.optimize(sphere, np.zeros(N))
    b = CMAESTrainer(cfg, seed=123)
    b.load_state_dict(sd)
    assert_same(b.optimize(sphere, np.zeros(N)), expected)
    with pytest.raises(ValueError, match="state"):
        b.load_state_dict({"seed": 1})
