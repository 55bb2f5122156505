from __future__ import annotations

import os
import pickle
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from agents import BayesPolicySearchAgent
from tests.test_agent import tiny, tiny_train_cmd

ROOT = Path(__file__).resolve().parents[1]


def _state(agent):
    return (
        [h["return"] for h in agent.history],
        agent.policy.get_flat(),
        [a.copy() for a in agent.world.data["obs"]],
    )


def _same(a, b):
    ra, pa, da = a
    rb, pb, db = b
    assert ra == rb
    assert torch.equal(pa, pb)
    assert len(da) == len(db) and all((x == y).all() for x, y in zip(da, db))


@pytest.mark.parametrize("variant", ["defaults", "linear", "zero_reward_mean"])
def test_resume_continues_bit_for_bit(tmp_path, variant):
    # with linear features the checkpoint also carries their fitted amplitudes; with a zero
    # reward prior mean the reward model's scale of uncentred targets
    extra = {
        "defaults": {},
        "linear": {"linear_features": True, "reward_linear_features": True},
        "zero_reward_mean": {"reward_prior_mean": "zero"},
    }[variant]
    cfg = tiny(episodes=4, eval_episodes=1, **extra)
    full = BayesPolicySearchAgent("Pendulum-v1", cfg, seed=5).learn(checkpoint_dir=tmp_path / "a")
    part = BayesPolicySearchAgent("Pendulum-v1", cfg, seed=5).learn(
        2, checkpoint_dir=tmp_path / "b"
    )
    assert part.num_episodes == 2
    resumed = BayesPolicySearchAgent.resume(tmp_path / "b").learn(checkpoint_dir=tmp_path / "b")
    _same(_state(full), _state(resumed))


def test_corrupt_last_checkpoint_falls_back_to_previous(tmp_path):
    cfg = tiny(episodes=3, eval_episodes=0)
    BayesPolicySearchAgent("Pendulum-v1", cfg, seed=1).learn(checkpoint_dir=tmp_path)
    ckpt = tmp_path / "checkpoint.pt"
    ckpt.write_bytes(ckpt.read_bytes()[:100])  # truncated
    agent = BayesPolicySearchAgent.resume(tmp_path)
    assert agent.num_episodes == 2  # the previous checkpoint
    (tmp_path / "checkpoint.prev.pt").write_bytes(b"garbage")
    with pytest.raises(ValueError, match="cannot resume"):
        BayesPolicySearchAgent.resume(tmp_path)


class _Evil:
    def __reduce__(self):
        return (Path.touch, (Path(os.environ["EVIL_MARKER"]),))


def test_checkpoint_that_would_run_code_is_refused(tmp_path, monkeypatch):
    marker = tmp_path / "pwned"
    monkeypatch.setenv("EVIL_MARKER", str(marker))
    import hashlib

    from agents import persistence

    payload = pickle.dumps({"format": persistence.CHECKPOINT_FORMAT, "x": _Evil()})
    bad = tmp_path / "evil.pt"
    bad.write_bytes(payload)  # a bare pickle: no header
    with pytest.raises(ValueError, match="not a bayes-policy-search checkpoint"):
        BayesPolicySearchAgent.load(bad)
    # framed like a real checkpoint, with a valid checksum: torch's safe loader refuses it
    digest = hashlib.sha256(payload).hexdigest().encode()
    bad.write_bytes(persistence.MAGIC + digest + b"\n" + payload)
    with pytest.raises(ValueError, match="cannot be loaded safely"):
        BayesPolicySearchAgent.load(bad)
    assert not marker.exists()


def _train_cmd(logdir, *extra):
    return tiny_train_cmd(logdir, 4, 15, *extra)


def _final_returns(run_dir):
    agent = BayesPolicySearchAgent.load(run_dir / "agent.pt")
    return [h["return"] for h in agent.history], agent.policy.get_flat()


@pytest.fixture(scope="module")
def uninterrupted_run(tmp_path_factory):
    """The run directory of the uninterrupted reference that every kill point is held to."""
    ref = tmp_path_factory.mktemp("ref")
    subprocess.run(_train_cmd(ref), check=True, timeout=300)
    (ref_dir,) = list(ref.iterdir())
    return ref_dir


@pytest.mark.parametrize("kill_after_episodes", [1, 2])
def test_kill_9_then_resume_equals_uninterrupted(tmp_path, uninterrupted_run, kill_after_episodes):
    ref_dir = uninterrupted_run
    logdir = tmp_path / "killed"
    proc = subprocess.Popen(_train_cmd(logdir))
    deadline = time.time() + 240
    while time.time() < deadline:
        dirs = list(logdir.iterdir()) if logdir.exists() else []
        ck = dirs[0] / "checkpoint.pt" if dirs else None
        if ck is not None and ck.exists():
            try:
                n = BayesPolicySearchAgent.load(ck).num_episodes
            except ValueError:  # caught mid-write: try again
                n = 0
            if n >= kill_after_episodes:
                break
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    (run_dir,) = list(logdir.iterdir())
    resume = [sys.executable, str(ROOT / "scripts" / "train.py"), "--resume", str(run_dir)]
    subprocess.run([*resume, "--quiet"], check=True, timeout=300)
    r1, p1 = _final_returns(ref_dir)
    r2, p2 = _final_returns(run_dir)
    assert r1 == r2 and torch.equal(p1, p2)
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run_dir))
    acc.Reload()
    steps = [e.step for e in acc.Scalars("rollout/episode_return")]
    assert steps == [1, 2, 3, 4]


_KILL_WORKER = r"""
import os, signal, sys
import torch
import agents.persistence as persistence
from agents import BayesPolicySearchAgent
from tests.test_agent import tiny, tiny_train_cmd

phase, directory = sys.argv[1], sys.argv[2]
agent = BayesPolicySearchAgent("Pendulum-v1", tiny(episodes=4, eval_episodes=1), seed=5)


def die():
    os.kill(os.getpid(), signal.SIGKILL)


if phase == "first":  # mid first (random) episode, step 10: only the start checkpoint exists
    orig_step, steps = agent.env.step, [0]

    def step(action):
        steps[0] += 1
        if steps[0] == 10:
            die()
        return orig_step(action)

    agent.env.step = step
elif phase == "fit":  # during the third epoch's model fit
    orig_fit, calls = agent.world.dynamics.fit, [0]

    def fit(*a, **k):
        calls[0] += 1
        if calls[0] == 2:
            die()
        return orig_fit(*a, **k)

    agent.world.dynamics.fit = fit
elif phase == "cmaes":  # mid-CMA-ES of the third episode's epoch
    agent.callback = lambda ev, info: (
        die() if ev == "generation" and info["episode"] == 2 and info["generation"] == 1 else None)
elif phase == "episode":  # mid real episode 3: after episode 2's 25-step evaluation, step 10
    orig_predict, steps = agent.predict, [0]

    def predict(*a, **k):
        if agent.num_episodes == 2:
            steps[0] += 1
            if steps[0] == 25 + 10:
                die()
        return orig_predict(*a, **k)

    agent.predict = predict
elif phase == "write":  # half-way through writing the fourth checkpoint (after episode 3)
    orig_write, writes = persistence._write, [0]

    def write(path, data):
        writes[0] += 1
        if writes[0] == 4:  # the checkpoints before episodes 1, 2 and 3 went through
            with open(path, "wb") as f:
                f.write(data[: len(data) // 2])
                f.flush()
            die()
        return orig_write(path, data)

    persistence._write = write
agent.learn(checkpoint_dir=directory)
"""


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    d = tmp_path_factory.mktemp("full")
    cfg = tiny(episodes=4, eval_episodes=1)
    return _state(BayesPolicySearchAgent("Pendulum-v1", cfg, seed=5).learn(checkpoint_dir=d))


@pytest.mark.parametrize("phase", ["first", "fit", "cmaes", "episode", "write"])
def test_kill_9_in_each_phase_then_resume_is_identical(tmp_path, phase, uninterrupted):
    proc = subprocess.run(
        [sys.executable, "-c", _KILL_WORKER, phase, str(tmp_path)],
        cwd=ROOT,
        timeout=300,
        capture_output=True,
        text=True,
    )
    assert proc.returncode == -signal.SIGKILL, proc.stderr  # it really was killed mid-run
    resumed = BayesPolicySearchAgent.resume(tmp_path)
    assert resumed.num_episodes == (0 if phase == "first" else 2)
    resumed.learn(checkpoint_dir=tmp_path)
    _same(uninterrupted, _state(resumed))
