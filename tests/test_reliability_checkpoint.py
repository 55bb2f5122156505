"""Checkpoints that cannot lose a good state, and that say what they belong to."""

from __future__ import annotations

import json
import subprocess
import sys
import warnings
from pathlib import Path

import pytest
import torch

from agents import BayesPolicySearchAgent, persistence
from tests.test_agent import tiny

ROOT = Path(__file__).resolve().parents[1]


def _run(tmp_path, episodes=2, env_id="Pendulum-v1", **kw):
    agent = BayesPolicySearchAgent(env_id, tiny(env_id, eval_episodes=0, **kw), seed=1)
    agent.learn(episodes, checkpoint_dir=tmp_path)
    return agent


def _truncate(path: Path) -> None:
    path.write_bytes(path.read_bytes()[:200])


def test_truncated_checkpoint_falls_back_with_a_warning_naming_the_file(tmp_path):
    _run(tmp_path, 2)
    _truncate(tmp_path / "checkpoint.pt")
    with pytest.warns(RuntimeWarning, match=r"resumed from .*checkpoint\.prev\.pt because"):
        agent = BayesPolicySearchAgent.resume(tmp_path)
    assert agent.num_episodes == 1


def test_a_corrupt_checkpoint_is_never_rotated_over_the_good_one(tmp_path):
    _run(tmp_path, 2)
    _truncate(tmp_path / "checkpoint.pt")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        agent = BayesPolicySearchAgent.resume(tmp_path)
    good_prev = (tmp_path / "checkpoint.prev.pt").read_bytes()
    agent.checkpoint(tmp_path)  # the corrupt current is overwritten, not rotated
    assert (tmp_path / "checkpoint.prev.pt").read_bytes() == good_prev
    assert BayesPolicySearchAgent.load(tmp_path / "checkpoint.pt").num_episodes == 1


@pytest.mark.parametrize("flip", [50, -10])
def test_a_flipped_byte_is_caught_by_the_checksum(tmp_path, flip):
    _run(tmp_path, 1)
    path = tmp_path / "checkpoint.pt"
    data = bytearray(path.read_bytes())
    data[flip] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(ValueError, match=r"checksum mismatch|no header"):
        BayesPolicySearchAgent.load(path)


def _rewrite(path: Path, change) -> None:
    state = persistence.read_checkpoint(path)
    change(state)
    persistence.atomic_save(state, path)


@pytest.mark.parametrize(
    ("change", "fragment"),
    [
        (lambda s: s.pop("world"), "does not match the agent it describes: KeyError"),
        (lambda s: s["world"]["dynamics"].update(x_mean=torch.zeros(9)), "does not match"),
        (lambda s: s.update(num_episodes=5), "num_episodes 5 disagrees with the 1 episodes"),
        (lambda s: s.update(config_hash="0" * 12), "does not match its config hash"),
        (lambda s: s.update(spaces=[4, 1]), r"is for \(S, A\) = \(4, 1\)"),
        (lambda s: s.update(agent="DDPGAgent"), "is a DDPGAgent checkpoint"),
    ],
)
def test_a_checkpoint_inconsistent_with_itself_is_refused(tmp_path, change, fragment):
    _run(tmp_path, 1)
    _rewrite(tmp_path / "checkpoint.pt", change)
    with pytest.raises(ValueError, match=fragment) as exc:
        BayesPolicySearchAgent.load(tmp_path / "checkpoint.pt")
    assert "\n" not in str(exc.value)
    # resume tries the next candidate, and says which file it used
    with pytest.warns(RuntimeWarning, match="checkpoint.prev.pt"):
        assert BayesPolicySearchAgent.resume(tmp_path).num_episodes == 0


def test_both_checkpoints_corrupt_is_one_line(tmp_path):
    _run(tmp_path, 2)
    _truncate(tmp_path / "checkpoint.pt")
    _truncate(tmp_path / "checkpoint.prev.pt")
    with pytest.raises(ValueError, match="cannot resume from") as exc:
        BayesPolicySearchAgent.resume(tmp_path)
    assert "\n" not in str(exc.value) and "weights_only" not in str(exc.value)


def test_the_first_episode_is_resumable(tmp_path):
    agent = BayesPolicySearchAgent("Pendulum-v1", tiny(eval_episodes=0), seed=3)
    agent.learn(2, checkpoint_dir=tmp_path / "a")
    # a run stopped before its first episode ended left the checkpoint written before it
    state = BayesPolicySearchAgent("Pendulum-v1", tiny(eval_episodes=0), seed=3)
    state.checkpoint(tmp_path / "b")
    resumed = BayesPolicySearchAgent.resume(tmp_path / "b").learn(2, checkpoint_dir=tmp_path / "b")
    assert [h["return"] for h in resumed.history] == [h["return"] for h in agent.history]


def test_a_checkpoint_of_another_env_is_not_resumed(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"env_id": "Pendulum-v1"}))
    mc = BayesPolicySearchAgent(
        "MountainCarContinuous-v0", tiny("MountainCarContinuous-v0", eval_episodes=0)
    )
    mc.checkpoint(run)
    before = sorted(p.name for p in run.iterdir())
    proc = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "train.py"), "--resume", str(run), "--quiet"],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert proc.returncode != 0
    assert "is a run of Pendulum-v1, but its checkpoint.pt is of MountainCarContinuous-v0" in (
        proc.stderr
    )
    assert sorted(p.name for p in run.iterdir()) == before  # nothing written, nothing lost


def test_a_kill_during_the_fallbacks_first_save_keeps_a_loadable_checkpoint(tmp_path, monkeypatch):
    _run(tmp_path, 2)
    _truncate(tmp_path / "checkpoint.pt")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        agent = BayesPolicySearchAgent.resume(tmp_path)  # from checkpoint.prev.pt

    class Killed(BaseException):
        pass

    def half_then_die(path, data):  # what a kill -9 half-way through the write leaves
        path.write_bytes(data[: len(data) // 2])
        raise Killed

    monkeypatch.setattr(persistence, "_write", half_then_die)
    with pytest.raises(Killed):
        agent.learn(3, checkpoint_dir=tmp_path)
    monkeypatch.undo()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        again = BayesPolicySearchAgent.resume(tmp_path)
    assert again.num_episodes == 1  # the good previous checkpoint survived


@pytest.mark.parametrize("signum", ["SIGINT", "SIGTERM"])
def test_a_signal_during_a_checkpoint_write_waits_until_the_write_is_done(
    tmp_path, monkeypatch, signum
):
    """Ctrl-C (or SIGTERM turned into KeyboardInterrupt, as train.py does) half-way through
    the rotation and write is handled after it: both files load, the newest has the episode."""
    import os
    import signal

    sig = getattr(signal, signum)
    old_handler, old_int = signal.getsignal(sig), signal.getsignal(signal.SIGINT)
    # a process started in the background (``cmd &``) inherits SIGINT ignored: give it
    # Python's default, the handler an interactive run has
    signal.signal(signal.SIGINT, signal.default_int_handler)
    if sig == signal.SIGTERM:

        def _interrupt(signum, frame):
            raise KeyboardInterrupt

        signal.signal(sig, _interrupt)
    import threading

    agent = _run(tmp_path, 1)
    write, sent = persistence._write, []
    idle = threading.Event()  # another thread, as TensorBoard's writer: the OS may signal it
    other = threading.Thread(target=idle.wait, daemon=True)
    other.start()

    def signal_mid_write(path, data):
        os.kill(os.getpid(), sig)  # arrives while the file is being written
        sent.append(path.name)
        write(path, data)

    monkeypatch.setattr(persistence, "_write", signal_mid_write)
    try:
        with pytest.raises(KeyboardInterrupt):
            agent.learn(2, checkpoint_dir=tmp_path)
    finally:
        if sig == signal.SIGTERM:  # SIGINT keeps Python's default until the end
            signal.signal(sig, old_handler)
        idle.set()
    monkeypatch.undo()
    assert sent == ["checkpoint.pt.tmp"]  # the interrupt came in the first write of episode 2
    assert BayesPolicySearchAgent.load(tmp_path / "checkpoint.pt").num_episodes == 2
    assert BayesPolicySearchAgent.load(tmp_path / "checkpoint.prev.pt").num_episodes == 1
    assert not (tmp_path / "checkpoint.pt.tmp").exists()
    # outside a write the signal is not held back
    try:
        with pytest.raises(KeyboardInterrupt):
            with persistence.deferred_signals():
                pass
            os.kill(os.getpid(), signal.SIGINT)
            for _ in range(1000):  # a few bytecodes for the handler to run
                pass
    finally:
        signal.signal(signal.SIGINT, old_int)
