"""The common CLI mistakes: a one-line error, and nothing left behind or lost."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TRAIN = [sys.executable, str(ROOT / "scripts" / "train.py")]
TINY = ["--episodes", "1"]  # every case fails before any training


def _run(args, timeout=120):
    return subprocess.run(
        [*TRAIN, *args, "--quiet"], capture_output=True, text=True, timeout=timeout
    )


def _error_line(proc) -> str:
    assert proc.returncode != 0, proc.stdout
    lines = [ln for ln in proc.stderr.strip().splitlines() if ln.strip()]
    assert len(lines) == 1, proc.stderr  # one line, no traceback
    return lines[0]


@pytest.mark.parametrize(
    ("args", "fragment"),
    [
        (["--env", "Pendulum-v9"], "Pendulum-v1"),
        (["--env", "CartPole-v1"], "continuous actions"),
        (["--horizon", "1000000000"], "GiB"),
        (["--device", "nonsense"], "unknown device"),
        (["--device", "meta"], "not supported"),
        (["--agent", "ddpg", "--device", "nonsense"], "unknown device"),
        (["--seed", "-3"], "seed must be an integer >= 0"),
        (["--reward-prior-check", "0", "--env", "MountainCarContinuous-v0"], "reward_prior_check"),
        (["--agent", "ddpg", "--horizon", "3"], "Unrecognized options: --horizon"),
        (["--shared-covariance", "no"], "Unrecognized options: no"),
    ],
)
def test_bad_flags_give_one_line_and_leave_no_run_dir(tmp_path, args, fragment):
    proc = _run([*TINY, "--logdir", str(tmp_path / "runs"), *args])
    assert fragment in _error_line(proc)
    runs = tmp_path / "runs"
    assert not runs.exists() or list(runs.iterdir()) == []  # no orphan run dir


def test_logdir_that_is_a_file(tmp_path):
    f = tmp_path / "file"
    f.write_text("keep me")
    assert "is a file, not a directory" in _error_line(_run([*TINY, "--logdir", str(f)]))
    assert f.read_text() == "keep me"


def test_logdir_under_proc(tmp_path):
    assert "cannot create --logdir" in _error_line(_run([*TINY, "--logdir", "/proc/bps-runs"]))


@pytest.mark.skipif(os.geteuid() == 0, reason="root can write anywhere")
def test_logdir_read_only(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    assert "not writable" in _error_line(_run([*TINY, "--logdir", str(ro)]))


def test_resume_refuses_other_flags_and_files(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    line = _error_line(_run(["--resume", str(run), "--env", "X", "--horizon", "5"]))
    assert "cannot change it" in line
    for flags in (["--env", "X"], ["--agent", "ddpg", "--episodes", "5"], ["--seed=3"]):
        line = _error_line(_run(["--resume", str(run), *flags]))  # script flags too
        assert f"{flags[0].split('=')[0]} cannot change it" in line, flags
    (run / "checkpoint.pt").write_bytes(b"x")
    assert "not a file" in _error_line(_run(["--resume", str(run / "checkpoint.pt")]))
    assert "cannot resume" in _error_line(_run(["--resume", str(run)]))


def _train_module():
    sys.path.insert(0, str(ROOT / "scripts"))
    try:
        import importlib

        return importlib.import_module("train")
    finally:
        sys.path.pop(0)


def test_two_runs_in_the_same_second_get_their_own_dirs(tmp_path):
    train = _train_module()
    a = train.new_run_dir(tmp_path, "Pendulum-v1__bps__0__123")
    b = train.new_run_dir(tmp_path, "Pendulum-v1__bps__0__123")
    assert a != b and a.is_dir() and b.is_dir()


def _children(pid: int) -> list[int]:
    """The processes whose parent is ``pid`` (Linux's /proc)."""
    found = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue
        if int(fields[1]) == pid:
            found.append(int(stat.parent.name))
    return found


@pytest.mark.parametrize("group", [False, True], ids=["process", "process_group"])
def test_sigterm_prints_a_resume_command_that_works(tmp_path, group):
    """``kill PID``, and ``kill -TERM -PGID`` as a batch scheduler or ``docker stop`` sends it
    (the rollout worker process stops too, at once). Which process sees the signal first is a
    race, so the group case can pass without the fix; the two tests below and
    tests/test_parallel.py pin the mechanism deterministically."""
    import signal
    import time

    if group and not Path("/proc/self/stat").is_file():
        pytest.skip("finding the rollout worker process needs Linux's /proc")
    proc = subprocess.Popen(
        [*TRAIN, "--episodes", "2", "--horizon", "3", "--particles", "3", "--eval-episodes", "0",
         "--restarts", "0", "--workers", "2",
         "--cmaes.generations", "300", "--logdir", str(tmp_path), "--quiet"],
        stderr=subprocess.PIPE, text=True, start_new_session=group,
    )  # fmt: skip
    deadline = time.time() + 120
    while time.time() < deadline:  # wait for the checkpoint after the random episode
        dirs = list(tmp_path.iterdir())
        if dirs and (dirs[0] / "checkpoint.prev.pt").exists():
            break
        time.sleep(0.2)
    if group:  # into the search, where the rollout worker process runs
        while time.time() < deadline and not _children(proc.pid):
            time.sleep(0.2)
        time.sleep(1.0)
        os.killpg(proc.pid, signal.SIGTERM)
    else:
        proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err[-3000:]
    command = err.strip().splitlines()[-1].split("continue with: ")[1].split()
    resumed = subprocess.run([*command, "--quiet"], capture_output=True, text=True, timeout=300)
    assert resumed.returncode == 0, resumed.stderr
    (run_dir,) = list(tmp_path.iterdir())
    assert (run_dir / "agent.pt").is_file()


class _StoppedAgent:
    """learn() receives a SIGTERM that something on the way out turns into another error."""

    def __init__(self, train, signalled: bool):
        self.train, self.signalled = train, signalled

    def learn(self, episodes, checkpoint_dir):
        import signal

        if not self.signalled:
            raise RuntimeError("a rollout worker failed: ValueError: bad")
        try:
            self.train._interrupt(signal.SIGTERM, None)
        except KeyboardInterrupt:
            raise RuntimeError("a rollout worker process died") from None


def test_an_interrupt_that_turns_into_another_error_still_ends_resumable(
    tmp_path, monkeypatch, capsys
):
    train = _train_module()
    monkeypatch.setattr(train, "_INTERRUPTED", [])
    code = train.train_and_finish(_StoppedAgent(train, True), tmp_path, 0.0, quiet=True)
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 130
    assert err[0] == "while stopping: RuntimeError: a rollout worker process died"
    assert err[-1].endswith(f"--resume {tmp_path}") and "continue with: " in err[-1]


def test_an_error_without_an_interrupt_is_raised(tmp_path, monkeypatch):
    train = _train_module()
    monkeypatch.setattr(train, "_INTERRUPTED", [])
    with pytest.raises(RuntimeError, match="a rollout worker failed"):
        train.train_and_finish(_StoppedAgent(train, False), tmp_path, 0.0, quiet=True)


class _InterruptedDDPG:
    def learn(self, episodes):
        raise KeyboardInterrupt


def test_an_interrupted_ddpg_run_exits_130_and_says_it_does_not_resume(
    tmp_path, monkeypatch, capsys
):
    train = _train_module()
    monkeypatch.setattr(train, "_INTERRUPTED", [])
    code = train.train_ddpg_and_finish(_InterruptedDDPG(), tmp_path, None, 3, quiet=True)
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 130 and len(err) == 1
    assert (
        err[0]
        == f"interrupted; DDPG runs do not resume (its TensorBoard events so far are in {tmp_path})"
    )
