"""Worker processes running an epoch's searches side by side, or sharing a generation's
candidates, give the single-process results."""

from __future__ import annotations

import os

import numpy as np
import pytest
import torch

from agents import BayesPolicySearchAgent
from bayes_policy_search.parallel import RolloutWorkers, SharedEngine, check_shareable
from tests.test_agent import tiny


def _history(agent):
    keys = ("return", "eval/mean_return", "cmaes/best_fitness", "rollout/imagined_return_H")
    return [[h.get(k) for k in keys] for h in agent.history]


def _learn(env_id, workers, events=None, **kw):
    config = tiny(env_id, episodes=3, restarts=1, max_episode_steps=30, **kw)

    def callback(event, info):
        if events is not None and event == "generation":
            events.append((info["episode"], info["generation"], info["fitness"].tolist()))

    agent = BayesPolicySearchAgent(env_id, config, seed=2, workers=workers, callback=callback)
    try:
        return agent.learn()
    finally:
        agent.close()


def test_two_workers_learn_what_one_does():
    """Pendulum (its thesis settings also judge a restart on a second, 200-step engine):
    workers 1 and 2 give the same CMA-ES fitness, policies and returns, bit for bit, on this
    machine's BLAS. Each candidate's rollout is computed alone, but a GEMM over a chunk may
    round differently from one over the whole batch (MountainCar below), so the promise is
    round-off per generation; what is exact is a rerun with the same workers."""
    events_one, events_two = [], []
    one, two = _learn("Pendulum-v1", 1, events_one), _learn("Pendulum-v1", 2, events_two)
    assert _history(two) == _history(one)
    assert torch.equal(two.policy.get_flat(), one.policy.get_flat())
    # the restart ran in the worker: its generations reach the callback after it, in order
    assert events_two == events_one and len(events_one) == 2 * 2 * one.config.cmaes.generations
    mc = [_learn("MountainCarContinuous-v0", w) for w in (2, 2, 1)]
    assert _history(mc[0]) == _history(mc[1])  # the same workers: identical
    first = [h[0]["cmaes/best_fitness"] for h in (mc[0].history[1:], mc[2].history[1:])]
    assert first[0] == pytest.approx(first[1], rel=1e-12, abs=1e-12)


def test_shared_engine_splits_any_population_in_order():
    agent = BayesPolicySearchAgent("Pendulum-v1", tiny(episodes=1), seed=0).learn()
    agent.world.fit()
    engine = agent.world.rollout_engine(agent.policy, 6, torch.device("cpu"))
    g = torch.Generator().manual_seed(0)
    starts = agent.world.sample_start_states(3, g)
    noise = engine.draw_noise(3, g)
    pool = RolloutWorkers(3)
    try:
        shared = pool.share(engine)
        for C in (1, 2, 5):
            thetas = torch.randn(C, agent.policy.num_params, generator=g, dtype=torch.float64)
            want = engine.evaluate(thetas, starts, noise)
            got = shared.evaluate(thetas, starts, noise)
            torch.testing.assert_close(got.returns, want.returns, rtol=1e-12, atol=1e-12)
            torch.testing.assert_close(
                got.particle_returns, want.particle_returns, rtol=1e-12, atol=1e-12
            )
            torch.testing.assert_close(got.end_states, want.end_states, rtol=1e-12, atol=1e-12)
            assert torch.equal(got.alive, want.alive)
        assert shared.horizon == 6 and shared.draw_noise is not None  # the rest is the engine's
        with pytest.raises(ValueError, match="thetas must be"):  # as in one process
            shared.evaluate(torch.zeros(4, 3, dtype=torch.float64), starts, noise)
        again = shared.evaluate(thetas, starts, noise)  # the pipes are still in step
        torch.testing.assert_close(again.returns, want.returns, rtol=1e-12, atol=1e-12)
        pool._conns[0].send(("evaluate", "nope", thetas, starts, noise))
        with pytest.raises(RuntimeError, match="a rollout worker failed: KeyError"):
            pool._collect(pool._conns[:1])
    finally:
        pool.close()


def test_bad_workers_are_one_line_errors():
    def reward(s, a, s2):  # a local function: cannot be pickled
        return -(s**2).sum(-1)

    cases = [
        (dict(workers=0), "workers must be"),
        (dict(workers=2.5), "workers must be an integer"),
        (dict(workers=2, reward_fn=reward), "cannot be pickled"),
        (dict(workers=2, start_state_fn=lambda P, g: torch.zeros(P, 3)), "cannot be pickled"),
    ]
    for kwargs, message in cases:
        config = tiny(reward="auto") if "reward_fn" in kwargs else tiny()
        with pytest.raises(ValueError) as e:
            BayesPolicySearchAgent("Pendulum-v1", config, **kwargs)
        assert message in str(e.value) and "\n" not in str(e.value), kwargs
    with pytest.raises(ValueError, match="device is cuda: use workers=1"):
        check_shareable(torch.device("cuda"), None)  # the agent checks its device first
    with pytest.raises(ValueError, match="workers >= 2"):
        RolloutWorkers(1)


def _where(engine, job, callback):  # a module-level job: the workers import it
    return job, os.getpid(), callback


def test_map_runs_jobs_side_by_side_one_per_process_in_order():
    """Rounds of ``workers`` jobs: the first of each here (with the callback), the others in
    the workers; the outcomes in the jobs' order."""
    agent = BayesPolicySearchAgent("Pendulum-v1", tiny(episodes=1), seed=0).learn()
    agent.world.fit()
    engine, _ = agent.world.search_engines(agent.policy, agent.device)
    pool = RolloutWorkers(2)
    try:
        out = pool.share(engine).map(_where, ["a", "b", "c"], callback="cb")
    finally:
        pool.close()
    assert [o[0] for o in out] == ["a", "b", "c"]
    assert [o[2] for o in out] == ["cb", None, "cb"]
    assert out[0][1] == out[2][1] == os.getpid() != out[1][1]


def test_checkpoint_holds_no_workers(tmp_path):
    agent = BayesPolicySearchAgent("Pendulum-v1", tiny(), seed=1, workers=2)
    try:
        agent.learn(checkpoint_dir=tmp_path)
    finally:
        agent.close()
    again = BayesPolicySearchAgent.load(tmp_path / "checkpoint.pt")
    assert again.workers == 1 and again.num_episodes == 2
    assert np.isfinite(again.history[-1]["return"])


def test_workers_start_with_learn_only_where_a_search_follows():
    """learn() starts the worker processes before the random episode (their imports overlap
    it and the first fit), and none for a call that runs no policy search."""
    agent = BayesPolicySearchAgent("Pendulum-v1", tiny(), seed=1, workers=2)
    try:
        agent.learn(1)  # the random episode only
        assert agent._pool is None
        agent.learn(2)
        assert agent._pool is not None and agent._pool.workers == 2
    finally:
        agent.close()
    assert agent._pool is None
    fresh = BayesPolicySearchAgent("Pendulum-v1", tiny(), seed=1, workers=2)
    random_episode, seen = fresh._random_episode, []

    def recording_random_episode():
        seen.append(fresh._pool is not None)  # the workers exist while it runs
        random_episode()

    fresh._random_episode = recording_random_episode
    try:
        fresh.learn(2)
    finally:
        fresh.close()
    assert seen == [True]


def test_train_script_workers_flag(tmp_path):
    """`train.py --workers 2` trains and resumes with two processes; a bad value is one line."""
    import json
    import subprocess

    from tests.test_agent import tiny_train_cmd

    proc = subprocess.run(
        tiny_train_cmd(tmp_path, 2, 2, "--workers", "2"), capture_output=True, text=True
    )
    assert proc.returncode == 0, proc.stderr
    (run,) = list(tmp_path.iterdir())
    assert json.loads((run / "summary.json").read_text())["episodes"] == 2
    assert json.loads((run / "run.json").read_text()) == {"threads": 1, "workers": 2}
    cmd = tiny_train_cmd(tmp_path, 2, 2)
    resumed = subprocess.run(  # takes the run's threads and workers from run.json
        [cmd[0], cmd[1], "--resume", str(run), "--episodes", "3", "--quiet"],
        capture_output=True,
        text=True,
    )
    assert resumed.returncode == 0, resumed.stderr
    assert json.loads((run / "summary.json").read_text())["episodes"] == 3
    bad = subprocess.run(tiny_train_cmd(tmp_path, 2, 2, "--workers", "0"), capture_output=True)
    assert bad.returncode != 0 and bad.stderr.decode().strip().count("\n") == 0
    assert b"--workers must be >= 1" in bad.stderr


def test_two_workers_split_a_feature_draw_ensemble():
    """The ensemble engine (feature_draws) goes to the workers whole: the same learning."""
    one = _learn("Pendulum-v1", 1, feature_draws=2)
    two = _learn("Pendulum-v1", 2, feature_draws=2)
    assert _history(two) == _history(one)
    assert torch.equal(two.policy.get_flat(), one.policy.get_flat())


class _DeadWorker:
    """A worker's pipe whose process a process-group SIGTERM has already stopped."""

    def __init__(self):
        self.sent = []

    def send(self, message):
        self.sent.append(message[0])

    def recv(self):
        raise EOFError


class _InterruptedEngine:
    def evaluate(self, thetas, start_states, noise, record=False):
        raise KeyboardInterrupt


def _interrupted(engine, job, callback):
    raise KeyboardInterrupt


def test_an_interrupt_during_a_search_is_not_masked_by_a_stopped_worker():
    pool = RolloutWorkers.__new__(RolloutWorkers)  # no processes: the pipe is a stand-in
    pool._conns, pool._procs = [_DeadWorker()], []
    shared = SharedEngine(_InterruptedEngine(), pool, "search")
    with pytest.raises(KeyboardInterrupt):
        shared.map(_interrupted, ["warm", "restart"])
    assert pool._conns[0].sent == ["call"]


def test_an_interrupt_during_a_generation_is_not_masked_by_a_stopped_worker():
    pool = RolloutWorkers.__new__(RolloutWorkers)  # no processes: the pipe is a stand-in
    pool._conns, pool._procs = [_DeadWorker()], []
    shared = SharedEngine(_InterruptedEngine(), pool, "search")
    with pytest.raises(KeyboardInterrupt):
        shared.evaluate(torch.zeros(4, 3), torch.zeros(2, 1), None)
    assert pool._conns[0].sent == ["evaluate"]
