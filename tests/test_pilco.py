"""PILCO: moment matching against Monte Carlo, the controller and cost, and the agent surface."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
import warnings
from pathlib import Path

import gymnasium
import numpy as np
import pytest
import torch
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor

import agents.pilco as pilco_module
import agents.pilco_base as pilco_base
from agents import persistence
from agents.pilco import PILCOAgent, PILCOConfig, pilco_config
from agents.pilco_control import (
    RBFController,
    expected_saturating_cost,
    saturating_cost,
    sin_squash_moments,
)
from agents.pilco_gp import (
    SEGaussianProcess,
    _WeightedExpSum,
    fit_se_hyperparameters,
    se_moment_match,
    select_subset,
)
from tests.test_reliability_checkpoint import _rewrite  # the checkpoint editor both use

F64 = torch.float64
MC = 100_000
TOL_SE = 5.0  # Monte Carlo standard errors


def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _random_gaussian(E: int, g: torch.Generator, scale: float = 0.4) -> tuple[torch.Tensor, ...]:
    m = 0.3 * torch.randn(1, E, generator=g, dtype=F64)
    A = scale * torch.randn(E, E, generator=g, dtype=F64)
    return m, (A @ A.T + 0.02 * torch.eye(E, dtype=F64))[None]


def _draws(m: torch.Tensor, S: torch.Tensor, n: int, g: torch.Generator) -> torch.Tensor:
    L = torch.linalg.cholesky(S[0])
    return m + torch.randn(n, m.shape[-1], generator=g, dtype=F64) @ L.T


def _assert_mc(exact: torch.Tensor, samples: torch.Tensor, what: str, atol: float = 1e-6) -> None:
    """``exact`` vs the mean over axis 0 of ``samples``, within TOL_SE standard errors."""
    est = samples.mean(0)
    se = samples.std(0) / np.sqrt(samples.shape[0])
    err = (exact - est).abs()
    assert torch.all(err <= TOL_SE * se + atol), f"{what}: exact {exact}, MC {est}, se {se}"


def _random_gp(g: torch.Generator, N: int = 25, E: int = 3, O: int = 2) -> SEGaussianProcess:
    X = torch.randn(N, E, generator=g, dtype=F64)
    Y = torch.randn(N, O, generator=g, dtype=F64)
    log_ls = torch.log(0.6 + torch.rand(O, E, generator=g, dtype=F64))
    log_sf = torch.log(0.5 + torch.rand(O, generator=g, dtype=F64))
    log_sn = torch.log(0.05 + 0.1 * torch.rand(O, generator=g, dtype=F64))
    return SEGaussianProcess(X, Y, log_ls, log_sf, log_sn)


# --------------------------------------------------------------------------- GP moment matching
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_gp_moment_matching_equals_monte_carlo(seed):
    g = _gen(seed)
    gp = _random_gp(g)
    m, S = _random_gaussian(3, g)
    mean, cov, io = gp.moment_match(m, S)
    x = _draws(m, S, MC, g)
    mu, var = gp.predict(x)  # (n, O): E[y | x], var[y | x]
    # Rao-Blackwellised: E[y] = E[mu(x)], cov[y] = cov[mu(x)] + diag E[var(x)]
    _assert_mc(mean[0], mu, "mean")
    dmu, dx = mu - mu.mean(0), x - x.mean(0)
    prod = dmu[:, :, None] * dmu[:, None, :] + torch.diag_embed(var)
    _assert_mc(cov[0], prod, "covariance")
    _assert_mc(io[0], dx[:, :, None] * dmu[:, None, :], "input-output covariance")


def test_gp_moment_matching_at_a_point_is_the_prediction():
    g = _gen(3)
    gp = _random_gp(g)
    m = torch.randn(2, 3, generator=g, dtype=F64)
    mean, cov, io = gp.moment_match(m, torch.zeros(2, 3, 3, dtype=F64))
    mu, var = gp.predict(m)
    torch.testing.assert_close(mean, mu)
    torch.testing.assert_close(torch.diagonal(cov, dim1=-2, dim2=-1), var)
    torch.testing.assert_close(
        cov - torch.diag_embed(var), torch.zeros_like(cov), atol=1e-9, rtol=0
    )
    torch.testing.assert_close(io, torch.zeros_like(io))


def test_moment_matching_gradients():
    g = _gen(4)
    gp = _random_gp(g, N=6, E=2, O=2)
    m0, S0 = _random_gaussian(2, g)

    def f(m, A):
        S = A @ A.transpose(-1, -2) + 0.05 * torch.eye(2, dtype=F64)
        mean, cov, io = gp.moment_match(m, S)
        return mean, cov, io

    A0 = torch.linalg.cholesky(S0[0])[None]
    assert torch.autograd.gradcheck(f, (m0.requires_grad_(), A0.requires_grad_()))
    left = 0.3 * torch.randn(2, 3, 5, 4, generator=g, dtype=F64, requires_grad=True)
    right = 0.3 * torch.randn(2, 3, 5, 4, generator=g, dtype=F64, requires_grad=True)
    W = torch.randn(3, 5, 5, generator=g, dtype=F64)
    assert torch.autograd.gradcheck(_WeightedExpSum.apply, (left, right, W))


def test_batched_moment_matching_equals_one_at_a_time():
    g = _gen(5)
    gp = _random_gp(g)
    ms, Ss = zip(*(_random_gaussian(3, g) for _ in range(3)))
    mean, cov, io = gp.moment_match(torch.cat(ms), torch.cat(Ss))
    for b in range(3):
        mb, cb, ib = gp.moment_match(ms[b], Ss[b])
        torch.testing.assert_close(mean[b], mb[0])
        torch.testing.assert_close(cov[b], cb[0])
        torch.testing.assert_close(io[b], ib[0])


def test_hyperparameter_fit_raises_the_marginal_likelihood_and_fits():
    g = _gen(6)
    X = torch.rand(60, 2, generator=g, dtype=F64) * 4 - 2
    Y = torch.stack([torch.sin(2 * X[:, 0]), X[:, 1] ** 2], -1)
    Y = Y + 0.01 * torch.randn(60, 2, generator=g, dtype=F64)
    gp = SEGaussianProcess.fit(X, Y, iterations=40)
    Xt = torch.rand(200, 2, generator=g, dtype=F64) * 3 - 1.5
    Yt = torch.stack([torch.sin(2 * Xt[:, 0]), Xt[:, 1] ** 2], -1)
    mu, _ = gp.predict(Xt)
    assert ((mu - Yt) ** 2).mean().sqrt() < 0.05
    assert torch.all(gp.noise_var.sqrt() < 0.05)
    init = fit_se_hyperparameters(X, Y, iterations=0)
    assert not torch.equal(init[0], gp.log_ls)


@pytest.mark.parametrize("method", ["greedy", "random"])
def test_subset_selection(method):
    g = _gen(7)
    X = torch.randn(300, 3, generator=g, dtype=F64)
    idx = select_subset(X, 40, method=method, generator=g)
    assert idx.shape == (40,) and torch.equal(idx, idx.unique())
    assert torch.equal(select_subset(X[:30], 40, method=method), torch.arange(30))
    gp = SEGaussianProcess.fit(X, X[:, :1] ** 2, iterations=5, max_points=50, subset=method)
    assert gp.X.shape == (50, 3)
    with pytest.raises(ValueError, match="subset method"):
        select_subset(X, 10, method="fitc")


# --------------------------------------------------------------------------- controller and cost
def test_expected_saturating_cost_equals_monte_carlo():
    g = _gen(8)
    m, S = _random_gaussian(3, g)
    target = torch.tensor([0.5, -0.2, 0.0], dtype=F64)
    weights = torch.tensor([1.0, 2.0, 0.0], dtype=F64)  # a dropped dimension
    exact = expected_saturating_cost(m, S, target, weights, 0.7)
    x = _draws(m, S, MC, g)
    _assert_mc(exact, saturating_cost(x, target, weights, 0.7)[:, None], "expected cost")
    point = expected_saturating_cost(m, torch.zeros_like(S), target, weights, 0.7)
    torch.testing.assert_close(point, saturating_cost(m, target, weights, 0.7))


def test_sine_squashing_moments_equal_monte_carlo():
    g = _gen(9)
    m, S = _random_gaussian(2, g, scale=0.7)
    mean, cov, gain = sin_squash_moments(m, S)
    u = _draws(m, S, MC, g)
    s = torch.sin(u)
    _assert_mc(mean[0], s, "mean")
    ds, du = s - s.mean(0), u - u.mean(0)
    _assert_mc(cov[0], ds[:, :, None] * ds[:, None, :], "covariance")
    _assert_mc(S[0] * gain[0], du[:, :, None] * ds[:, None, :], "cov[u, sin u]")


def _controller(g: torch.Generator, gain: float = 10.0) -> RBFController:
    c = RBFController(3, 2, 12, [-2.0, -1.0], [2.0, 3.0], generator=g)
    with torch.no_grad():
        c.targets.mul_(gain)  # RBF outputs of order 1: the sine is far from linear
    return c


def test_rbf_network_moment_matching_equals_monte_carlo():
    g = _gen(10)
    c = _controller(g)
    m, S = _random_gaussian(3, g)
    with torch.no_grad():
        ls, sf2, beta = c._beta()
        mean, cov, io = se_moment_match(m, S, c.centers, beta, ls, sf2)
        x = _draws(m, S, MC, g)
        p = c.unsquashed(x)
    _assert_mc(mean[0], p, "mean")
    dp, dx = p - p.mean(0), x - x.mean(0)
    _assert_mc(cov[0], dp[:, :, None] * dp[:, None, :], "covariance")
    _assert_mc(io[0], dx[:, :, None] * dp[:, None, :], "input-output covariance")


def test_squashed_controller_moment_matching_close_to_monte_carlo():
    """The sine step takes the RBF output Gaussian (PILCO's approximation): close to Monte Carlo
    where the RBF output is nearly Gaussian (within 3% of the largest entry), exact at a
    point."""
    g = _gen(11)
    c = _controller(g, gain=3.0)
    m, S = _random_gaussian(3, g, scale=0.1)
    with torch.no_grad():
        mean, cov, cross = c.moment_match(m, S)
        x = _draws(m, S, MC, g)
        u = c(x)
        du, dx = u - u.mean(0), x - x.mean(0)
        for exact, mc in (
            (mean[0], u.mean(0)),
            (cov[0], du.T @ du / MC),
            (cross[0], dx.T @ du / MC),
        ):
            assert torch.all((exact - mc).abs() <= 0.03 * exact.abs().max()), (exact, mc)
        point, pcov, _ = c.moment_match(m, torch.zeros_like(S))
        torch.testing.assert_close(point, c(m))
        torch.testing.assert_close(pcov, torch.zeros_like(pcov), atol=1e-12, rtol=0)
    assert torch.all(c(10 * torch.randn(100, 3, generator=g, dtype=F64)) <= torch.tensor([2, 3]))


# --------------------------------------------------------------------------- the agent
TINY = PILCOConfig(
    episodes=2,
    horizon=5,
    basis_functions=5,
    policy_iterations=3,
    gp_iterations=5,
    max_data=30,
    start_samples=100,
    eval_episodes=2,
    max_episode_steps=20,
)


@pytest.fixture(scope="module")
def trained() -> PILCOAgent:
    return PILCOAgent("Pendulum-v1", TINY, seed=0).learn()


def test_history_and_evaluation_on_a_separate_env(monkeypatch):
    seen = []

    def spy(agent, env, **kw):
        seen.append(env)
        return real(agent, env, **kw)

    real = pilco_base.evaluate
    monkeypatch.setattr(pilco_base, "evaluate", spy)
    agent = PILCOAgent("Pendulum-v1", TINY, seed=0).learn()
    assert agent.eval_env is not agent.env and seen and all(e is agent.eval_env for e in seen)
    assert [h["episode"] for h in agent.history] == [1, 2]
    for h in agent.history:
        assert {"episode", "return", "steps", "eval/mean_return"} <= set(h)
        assert h["steps"] == 20 and np.isfinite(h["eval/mean_return"])
    # on demand, the same evaluation: the eval env, episodes of max_episode_steps
    assert agent.evaluate().mean == agent.history[-1]["eval/mean_return"]
    assert seen[-1] is agent.eval_env
    env = gymnasium.make("Pendulum-v1")
    on_object = PILCOAgent(env, TINY)
    assert on_object.env is env and on_object.eval_env is not env


def test_predict_shapes_and_sb3_surface(trained):
    obs = np.array([0.1, 0.9, -0.3], dtype=np.float32)
    action, state = trained.predict(obs, state="s", episode_start=np.array([True]))
    assert action.shape == (1,) and state == "s" and action.dtype == np.float32
    batch, _ = trained.predict(np.tile(obs, (4, 1)))
    assert batch.shape == (4, 1) and np.allclose(batch, action)
    assert np.all(
        np.abs(trained.predict(100 * np.random.default_rng(0).normal(size=(50, 3)))[0]) <= 2.0
    )
    env = Monitor(gymnasium.make("Pendulum-v1", max_episode_steps=10))
    mean, _ = evaluate_policy(trained, env, n_eval_episodes=1)
    assert np.isfinite(mean)
    with pytest.raises(ValueError, match="shape"):
        trained.predict(np.zeros(4))
    with pytest.raises(ValueError, match="NaN"):
        trained.predict(np.array([np.nan, 0.0, 0.0]))


def test_save_load_round_trip(trained, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    trained.save("x.pt")
    state = persistence.read_checkpoint(Path("x.pt"))  # checksummed, weights_only payload
    assert state["agent"] == "PILCOAgent" and state["env_id"] == "Pendulum-v1"
    assert state["spaces"] == [3, 1] and state["num_episodes"] == len(state["history"]) == 2
    loaded = PILCOAgent.load("x.pt")
    obs = np.random.default_rng(0).normal(size=(7, 3))
    assert np.array_equal(trained.predict(obs)[0], loaded.predict(obs)[0])
    assert loaded.history == trained.history and loaded.config == trained.config
    m0, S0 = trained.start_gaussian()
    with torch.no_grad():
        torch.testing.assert_close(loaded.rollout(m0, S0)[0], trained.rollout(m0, S0)[0])
    other = {"format": persistence.CHECKPOINT_FORMAT, "agent": "Other"}
    persistence.atomic_save(other, Path("y.pt"))
    with pytest.raises(ValueError, match="not a PILCOAgent checkpoint"):
        PILCOAgent.load("y.pt")


@pytest.mark.parametrize(
    ("change", "fragment"),
    [
        (None, r"corrupt or truncated \(checksum mismatch\)"),
        (lambda s: s.pop("controller"), "does not match the agent it describes: KeyError"),
        (lambda s: s.update(num_episodes=5), "num_episodes 5 disagrees with the 2 episodes"),
        (lambda s: s.update(history=s["history"][:1]), "disagrees with the 1 history rows"),
        (lambda s: s.update(spaces=[4, 1]), r"is for \(S, A\) = \(4, 1\)"),
        (lambda s: s.update(config_hash="0" * 12), "does not match its config hash"),
        (lambda s: s.update(agent="DeepPILCOAgent"), "not a PILCOAgent checkpoint"),
    ],
)
def test_a_truncated_or_inconsistent_file_is_a_one_line_error(trained, tmp_path, change, fragment):
    path = tmp_path / "x.pt"
    trained.save(path)
    if change is None:
        path.write_bytes(path.read_bytes()[:200])
    else:
        _rewrite(path, change)
    with pytest.raises(ValueError, match=fragment) as exc:
        PILCOAgent.load(path)
    assert "\n" not in str(exc.value)


def test_load_refuses_an_env_of_another_id(trained, tmp_path):
    trained.save(tmp_path / "x.pt")
    with pytest.raises(ValueError, match="is for 'Pendulum-v1', received an env of 'Mountain"):
        PILCOAgent.load(tmp_path / "x.pt", env="MountainCarContinuous-v0")
    assert PILCOAgent.load(tmp_path / "x.pt", env=gymnasium.make("Pendulum-v1")).num_episodes == 2


def test_load_asks_again_for_an_env_object_an_id_would_not_rebuild(tmp_path):
    agent = PILCOAgent(gymnasium.make("Pendulum-v1", g=5.0), TINY, seed=0)
    agent.save(tmp_path / "g5.pt")
    with pytest.raises(ValueError, match=r"pass env= \(Pendulum-v1 with kwargs \{'g': 5.0\}\)"):
        PILCOAgent.load(tmp_path / "g5.pt")  # not quietly on Pendulum-v1's own g = 10
    loaded = PILCOAgent.load(tmp_path / "g5.pt", env=gymnasium.make("Pendulum-v1", g=5.0))
    assert loaded.env.unwrapped.g == 5.0


SMALL = dataclasses.replace(TINY, episodes=3, eval_episodes=1, max_episode_steps=10)


@pytest.fixture(scope="module")
def uninterrupted() -> PILCOAgent:
    return PILCOAgent("Pendulum-v1", SMALL, seed=0).learn()


def assert_same_run(a, b) -> None:
    """Two PILCO-family agents with the same history (timings aside), data, controller and
    model, bit for bit."""
    keys = sorted({k for h in a.history for k in h if not k.startswith("time/")})
    assert [[h.get(k) for k in keys] for h in a.history] == [
        [h.get(k) for k in keys] for h in b.history
    ]
    assert torch.equal(a.X, b.X) and torch.equal(a.x0, b.x0)
    for x, y in zip(a.controller.state_dict().values(), b.controller.state_dict().values()):
        assert torch.equal(x, y)
    ma, mb = a._model_state(), b._model_state()
    assert ma.keys() == mb.keys() and all(torch.equal(ma[k], mb[k]) for k in ma)


@pytest.mark.parametrize("stop", [1, 2])
def test_resume_is_bit_identical(uninterrupted, tmp_path, stop):
    """Stopped after ``stop`` of 3 episodes (1: before the first fit; 2: with a fitted GP to
    warm-start from), resumed and continued: the uninterrupted run, exactly."""
    PILCOAgent("Pendulum-v1", SMALL, seed=0).learn(stop, checkpoint_dir=tmp_path)
    assert PILCOAgent.load(tmp_path / "checkpoint.prev.pt").num_episodes == stop - 1
    resumed = PILCOAgent.resume(tmp_path)
    assert resumed.num_episodes == stop
    resumed.learn(checkpoint_dir=tmp_path)
    assert_same_run(resumed, uninterrupted)
    assert PILCOAgent.load(tmp_path / "checkpoint.pt").num_episodes == 3


def test_resume_falls_back_to_the_previous_checkpoint_with_a_warning(tmp_path):
    PILCOAgent("Pendulum-v1", SMALL, seed=0).learn(2, checkpoint_dir=tmp_path)
    current = tmp_path / "checkpoint.pt"
    current.write_bytes(current.read_bytes()[:200])
    with pytest.warns(RuntimeWarning, match=r"resumed from .*checkpoint\.prev\.pt because"):
        agent = PILCOAgent.resume(tmp_path)
    assert agent.num_episodes == 1
    good_prev = (tmp_path / "checkpoint.prev.pt").read_bytes()
    agent.checkpoint(tmp_path)  # the corrupt current is overwritten, not rotated
    assert (tmp_path / "checkpoint.prev.pt").read_bytes() == good_prev
    current.write_bytes(b"")
    (tmp_path / "checkpoint.prev.pt").write_bytes(b"")
    with pytest.raises(ValueError, match="cannot resume from") as exc:
        PILCOAgent.resume(tmp_path)
    assert "\n" not in str(exc.value)


def test_train_cli_resumes_a_pilco_run(tmp_path):
    """``--agent pilco`` checkpoints; ``--resume`` picks the class from the checkpoint,
    continues, and the final agent reloads as a PILCOAgent."""
    train = [sys.executable, str(Path(__file__).resolve().parents[1] / "scripts" / "train.py")]
    tiny = ["--horizon", "5", "--basis-functions", "5", "--policy-iterations", "3",
            "--gp-iterations", "5", "--max-data", "30", "--start-samples", "100",
            "--eval-episodes", "1", "--max-episode-steps", "10"]  # fmt: skip
    first = subprocess.run(
        [*train, "--agent", "pilco", "--episodes", "1", *tiny, "--logdir", str(tmp_path),
         "--quiet"], capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert first.returncode == 0, first.stderr
    (run_dir,) = tmp_path.iterdir()
    assert PILCOAgent.load(run_dir / "checkpoint.prev.pt").num_episodes == 0
    one = PILCOAgent.load(run_dir / "agent.pt")
    resumed = subprocess.run(
        [*train, "--resume", str(run_dir), "--episodes", "2", "--quiet"],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert resumed.returncode == 0, resumed.stderr
    two = PILCOAgent.load(run_dir / "agent.pt")
    assert two.num_episodes == 2 and two.history[0] == one.history[0]
    assert json.loads((run_dir / "summary.json").read_text())["episodes"] == 2
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the newest checkpoint is the one resumed from
        assert PILCOAgent.resume(run_dir).num_episodes == 2


def test_same_seed_same_result(trained):
    again = PILCOAgent("Pendulum-v1", TINY, seed=0).learn()
    keys = ("return", "eval/mean_return", "train/expected_cost")
    assert [[h.get(k) for k in keys] for h in again.history] == [
        [h.get(k) for k in keys] for h in trained.history
    ]
    for p, q in zip(again.controller.parameters(), trained.controller.parameters()):
        assert torch.equal(p, q)
    other = PILCOAgent("Pendulum-v1", TINY, seed=1).learn()
    assert other.history[0]["return"] != trained.history[0]["return"]


class _Drift(gymnasium.Env):
    """x' = x + 0.1 u on a 2-D state: a task the library knows nothing about."""

    observation_space = gymnasium.spaces.Box(-10.0, 10.0, (2,), np.float64)
    action_space = gymnasium.spaces.Box(-1.0, 1.0, (2,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x = self.np_random.uniform(-1, 1, 2)
        return self.x.copy(), {}

    def step(self, action):
        self.x = self.x + 0.1 * np.asarray(action, dtype=np.float64)
        return self.x.copy(), -float(np.sum(self.x**2)), False, False, {}


def test_bad_input_and_a_task_without_a_target():
    with pytest.raises(ValueError, match="continuous actions"):
        PILCOAgent("CartPole-v1", TINY)
    with pytest.raises(ValueError, match="horizon must be >= 1"):
        PILCOConfig(horizon=0)
    with pytest.raises(ValueError, match="subset"):
        PILCOConfig(subset="fitc")
    with pytest.raises(ValueError, match="shape"):
        PILCOAgent("Pendulum-v1", TINY, target_state=(1.0, 0.0))
    gymnasium.register("PilcoDrift-v0", entry_point=_Drift, max_episode_steps=15)
    try:
        with pytest.raises(ValueError, match="no target state"):
            PILCOAgent("PilcoDrift-v0", TINY)
        agent = PILCOAgent("PilcoDrift-v0", TINY, target_state=(0.0, 0.0), cost_width=1.0)
        agent.learn()
        assert len(agent.history) == 2 and agent.history[1]["steps"] == 15
    finally:
        gymnasium.registry.pop("PilcoDrift-v0", None)


def test_per_task_defaults():
    assert pilco_config("Pendulum-v1") == pilco_module.PILCO_CONFIGS["Pendulum-v1"]
    assert pilco_config("MountainCarContinuous-v0").horizon > pilco_config("Pendulum-v1").horizon
    assert pilco_config("Unknown-v0", horizon=7).horizon == 7


@pytest.mark.slow
def test_pilco_improves_on_a_short_pendulum_swing_up():
    """Two learned controllers against the random one, on 100-step episodes."""
    cfg = pilco_config(
        "Pendulum-v1",
        episodes=3,
        horizon=40,
        policy_iterations=80,
        eval_episodes=5,
        max_episode_steps=100,
    )
    agent = PILCOAgent("Pendulum-v1", cfg, seed=0).learn()
    first = agent.history[0]["eval/mean_return"]
    best = max(h["eval/mean_return"] for h in agent.history[1:])
    assert best > first + 100, [h["eval/mean_return"] for h in agent.history]


def test_the_shared_base_agent_refuses_to_run_on_its_own():
    from agents.pilco_base import PILCOBaseAgent

    with pytest.raises(TypeError, match="cannot run on its own"):
        PILCOBaseAgent("Pendulum-v1")
