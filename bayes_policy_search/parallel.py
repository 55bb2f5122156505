"""Worker processes for one run's policy search: whole searches side by side, or each
generation's candidates shared (one run on several cores).

:class:`RolloutWorkers` starts ``workers - 1`` persistent processes (spawn context: the same on
Linux, macOS and Windows, and nothing global is changed). Once per epoch
:meth:`RolloutWorkers.share` sends them the epoch's :class:`~bayes_policy_search.rollout.
RolloutEngine` (fitted models, policy, embedding), pickled once; every generation
:meth:`SharedEngine.evaluate` splits the population into contiguous chunks, evaluates the
first in the calling process and the others in the workers, all under the same start states
and noise (common random numbers), and puts the returns back in order. Each candidate's
rollout is independent of the others in the batch, so the fitness is the single-process
engine's up to round-off: a GEMM over a chunk may round its last bits differently from one
over the whole batch (on Pendulum's thesis settings it does not, and learning is bit-identical;
on MountainCar's it can, tests/test_parallel.py). A rerun with the same ``workers`` is exact.
The workers run with the caller's torch thread count, so they pick the same history kernel.

Where an epoch runs several CMA-ES searches (``config.restarts``), :meth:`SharedEngine.map`
runs whole searches side by side instead, one per process, so that a generation costs no
hand-off: at small batches (10 particles per candidate) splitting a generation saves little,
since each process still pays every step's per-op cost. Each search draws from its own
streams (:func:`bayes_policy_search.search.search_jobs`), so where a search runs does not
change its result.

With a float32 history, one chunk that is computed again in float64 (the trust check of
:meth:`RolloutEngine.evaluate`) makes every chunk, in every process, float64 from then on, as
the single-process engine does for the whole population.
"""

from __future__ import annotations

import multiprocessing
import pickle
import signal
from collections.abc import Callable
from typing import Any

import torch
from torch import Tensor

from bayes_policy_search.rollout import RolloutEngine, RolloutNoise, RolloutResult

__all__ = ["RolloutWorkers", "SharedEngine", "check_shareable"]


def _worker_main(conn: Any, threads: int) -> None:  # pragma: no cover - runs in the child
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the caller's to handle
    torch.set_num_threads(threads)
    engines: dict[str, RolloutEngine] = {}
    while True:
        try:
            msg = conn.recv()
        except EOFError:
            return
        kind = msg[0]
        try:
            if kind == "close":
                return
            if kind == "engine":
                engines[msg[1]] = pickle.loads(msg[2])
                conn.send(("ok",))
            elif kind == "float64":
                engines[msg[1]]._float64_fallback = True
                conn.send(("ok",))
            elif kind == "call":  # fn(engine, job, None), fn a module-level function
                conn.send(("ok", msg[2](engines[msg[1]], msg[3], None)))
            elif kind == "evaluate":
                res = engines[msg[1]].evaluate(msg[2], msg[3], msg[4])
                conn.send(
                    (
                        "ok", res.returns, res.particle_returns, res.float64_rerun,
                        res.end_states, res.alive,
                    )
                )  # fmt: skip
        except Exception as exc:  # reported to the caller, one line
            text = (str(exc).splitlines() or [""])[0]
            conn.send(("error", f"{type(exc).__name__}: {text}"))


def _drain(conns: list[Any]) -> None:
    """Read (and drop) one reply from each of ``conns`` after this process failed mid-call."""
    for conn in conns:
        try:
            conn.recv()
        except (EOFError, OSError):  # a worker the same Ctrl-C/SIGTERM stopped first
            pass


def check_shareable(device: torch.device, *objects: Any) -> bytes:
    """The pickle of ``objects`` (the policy, reward, termination and start-state functions,
    or an engine holding them), or a one-line ValueError where rollouts on ``device`` with
    them cannot go to worker processes: not the CPU, or not picklable."""
    if torch.device(device).type != "cpu":
        raise ValueError(f"workers > 1 runs rollouts on the CPU; device is {device}: use workers=1")
    try:
        return pickle.dumps(objects[0] if len(objects) == 1 else objects)
    except Exception as exc:
        text = (str(exc).splitlines() or [""])[0]
        raise ValueError(
            f"workers > 1 sends the policy, reward_fn, terminal_fn and start_state_fn to other "
            f"processes, but they cannot be pickled ({type(exc).__name__}: {text}); define "
            f"them at module level, or use workers=1"
        ) from None


class RolloutWorkers:
    """``workers - 1`` helper processes for :class:`SharedEngine` (the caller is the first).

    Args:
        workers: processes per generation in total, >= 2.
        threads: torch threads of each worker (default: the caller's ``torch.get_num_threads()``
            now, so both sides choose the same history kernel).
    """

    def __init__(self, workers: int, threads: int | None = None) -> None:
        if not isinstance(workers, int) or isinstance(workers, bool) or workers < 2:
            raise ValueError(f"RolloutWorkers needs workers >= 2, received {workers!r}")
        threads = torch.get_num_threads() if threads is None else int(threads)
        ctx = multiprocessing.get_context("spawn")
        self._conns: list[Any] = []
        self._procs: list[Any] = []
        for _ in range(workers - 1):
            parent, child = ctx.Pipe()
            proc = ctx.Process(target=_worker_main, args=(child, threads), daemon=True)
            proc.start()
            child.close()
            self._conns.append(parent)
            self._procs.append(proc)

    @property
    def workers(self) -> int:
        return len(self._conns) + 1

    def _send(self, conns: list[Any], message: tuple) -> None:
        for conn in conns:
            conn.send(message)

    def _collect(self, conns: list[Any]) -> list[tuple]:
        """One reply from each of ``conns``, in order; a worker's error is raised here."""
        replies = []
        for conn in conns:
            try:
                reply = conn.recv()
            except EOFError:
                raise RuntimeError(
                    "a rollout worker process died; rerun with workers=1 to see why"
                ) from None
            if reply[0] == "error":
                raise RuntimeError(f"a rollout worker failed: {reply[1]}")
            replies.append(reply)
        return replies

    def share(self, engine: RolloutEngine, key: str = "search") -> SharedEngine:
        """Send ``engine`` to the workers (once per epoch) under ``key`` (replacing the one
        sent before under it) and return the engine that splits its populations over them.

        Raises:
            ValueError: the engine cannot be pickled (a lambda or a class defined in an
                interactive session as the policy, reward_fn or terminal_fn).
        """
        payload = check_shareable(engine.device, engine)
        self._send(self._conns, ("engine", key, payload))
        self._collect(self._conns)
        return SharedEngine(engine, self, key)

    def close(self) -> None:
        """Stop the worker processes (also done when the caller exits: they are daemons)."""
        for conn in self._conns:
            try:
                conn.send(("close",))
                conn.close()
            except (OSError, ValueError):
                pass
        for proc in self._procs:
            proc.join(timeout=5)
            if proc.is_alive():
                proc.terminate()
        self._conns, self._procs = [], []

    def __del__(self) -> None:  # pragma: no cover - best effort at garbage collection
        try:
            self.close()
        except Exception:
            pass


class SharedEngine:
    """A :class:`RolloutEngine` whose :meth:`evaluate` splits the candidates over
    :class:`RolloutWorkers`; every other attribute is the local engine's."""

    def __init__(self, engine: RolloutEngine, workers: RolloutWorkers, key: str) -> None:
        self.engine, self._workers, self._key = engine, workers, key

    def __getattr__(self, name: str) -> Any:
        return getattr(self.engine, name)

    def use_float64(self) -> None:
        """From now on every process computes this engine's rollouts in float64."""
        self.engine._float64_fallback = True
        self._workers._send(self._workers._conns, ("float64", self._key))
        self._workers._collect(self._workers._conns)

    def map(self, fn: Callable[..., Any], jobs: list[Any], callback: Any = None) -> list[Any]:
        """``[fn(engine, job, cb) for job in jobs]`` with the jobs side by side: in rounds of
        ``workers`` jobs, the first of each round in this process (``cb = callback``), the
        others in the workers (``cb = None``), each on its process's copy of the engine.
        ``fn`` must be a module-level function and the jobs picklable."""
        conns = self._workers._conns
        out: list[Any] = []
        for r in range(0, len(jobs), len(conns) + 1):
            here, *there = jobs[r : r + len(conns) + 1]
            used = conns[: len(there)]
            for conn, job in zip(used, there):
                conn.send(("call", self._key, fn, job))
            try:
                local = fn(self.engine, here, callback)
            except BaseException:  # the workers' replies are read, so the pipes stay in step
                _drain(used)
                raise
            out += [local, *(reply[1] for reply in self._workers._collect(used))]
        return out

    def evaluate(
        self, thetas: Tensor, start_states: Tensor, noise: RolloutNoise, *, record: bool = False
    ) -> RolloutResult:
        """As :meth:`RolloutEngine.evaluate`; ``record=True`` runs in this process only."""
        thetas = torch.as_tensor(thetas)
        conns = self._workers._conns
        if record or thetas.dim() != 2 or thetas.shape[0] < 2 or not conns:
            return self.engine.evaluate(thetas, start_states, noise, record=record)
        chunks = list(torch.tensor_split(thetas, min(len(conns) + 1, thetas.shape[0])))
        used = conns[: len(chunks) - 1]
        for conn, chunk in zip(used, chunks[1:]):
            conn.send(("evaluate", self._key, chunk, start_states, noise))
        try:
            local = self.engine.evaluate(chunks[0], start_states, noise)
        except BaseException:  # the workers' replies are read, so the pipes stay in step
            _drain(used)
            raise  # what stopped this process, not a worker's EOF on the way out
        replies = self._workers._collect(used)
        reruns = [local.float64_rerun, *(r[3] for r in replies)]
        if any(reruns) and not all(reruns):  # float64 everywhere, as in one process
            self.use_float64()
            return self.evaluate(thetas, start_states, noise)
        result = RolloutResult(
            torch.cat([local.returns, *(r[1] for r in replies)]),
            torch.cat([local.particle_returns, *(r[2] for r in replies)]),
        )
        result.end_states = torch.cat([local.end_states, *(r[4] for r in replies)])
        result.alive = torch.cat([local.alive, *(r[5] for r in replies)])
        result.float64_rerun = any(reruns)
        return result
