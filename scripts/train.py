"""Train Bayesian policy search on a gymnasium task.

    python scripts/train.py --env Pendulum-v1
    python scripts/train.py --env MountainCarContinuous-v0 --episodes 3 --reward known

Each run gets its own directory ``{logdir}/{env}__{agent}__{seed}__{time}`` with
``config.json``, ``run.json`` (threads and workers), the TensorBoard events (``tensorboard
--logdir runs``) and the final agent ``agent.pt``, which is reloaded and evaluated once at the
end to prove the checkpoint. Runs of bps, pilco and deep_pilco checkpoint after every episode
and continue with ``--resume``.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import io
import json
import os
import re
import shutil
import signal
import sys
import time
from pathlib import Path
from typing import Any

import torch
import tyro
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from agents import persistence
from agents.bps import BayesPolicySearchAgent
from bayes_policy_search import BPSConfig, thesis_config
from bayes_policy_search.envs import make_env

SCRIPT_FLAGS = """script flags (every other flag is a field of the agent's config, below):
  --env ID            gymnasium id (default Pendulum-v1)
  --agent {bps,ddpg,pilco,deep_pilco}
                      bps: Bayesian policy search (default); ddpg: the SB3 baseline;
                      pilco, deep_pilco: the thesis's 4.3 baselines
  --episodes N        real episodes in total, the random one included
  --seed N            the agent's seed (default 0)
  --logdir DIR        parent directory of run directories (default runs)
  --device DEV        cpu or cuda (default cpu)
  --threads N         torch CPU threads (default 1; on small shared machines 2 threads
                      were seen to run much slower, BENCHMARKS.md); with --resume the
                      run's own unless given (the same seed, threads and workers give the
                      same run, bit for bit)
  --workers N         bps: processes that run an epoch's CMA-ES searches side by side
                      (restarts > 0: the same results as 1 process) or share a single
                      search's generations (results differ from 1 process by round-off,
                      which CMA-ES can amplify); default 2 where there are 2 CPUs, else 1;
                      1.2-1.6x faster on 2 idle cores, BENCHMARKS.md; with --resume the
                      run's own unless given
  --resume RUN_DIR    continue the bps, pilco or deep_pilco run in RUN_DIR from its last
                      checkpoint (with its own config and agent kind; only --episodes, to
                      extend it, --quiet, --threads and --workers apply)
  --quiet             no console progress

A task whose reward model is fitted by LML (reward_prior None) takes a hand-set reward prior
from --reward-prior.lengthscale, .signal-std, .noise-std, .prior-std: any of them turns it on,
with RewardPrior's defaults for the others.
"""


def script_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(add_help=False)
    p.add_argument("-h", "--help", action="store_true")
    p.add_argument("--env", default="Pendulum-v1")
    p.add_argument("--agent", choices=["bps", "ddpg", "pilco", "deep_pilco"], default="bps")
    p.add_argument("--episodes", type=int)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--logdir", default="runs")
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--workers", type=int, default=None)
    p.add_argument("--resume", metavar="RUN_DIR")
    p.add_argument("--quiet", action="store_true")
    return p


RUN_FILE = "run.json"
"""In a run dir: the --threads and --workers it ran with (its results depend on them)."""
RUN_FLAGS = ("--env", "--agent", "--seed", "--logdir", "--device")
"""Script flags that describe a run; ``--resume`` takes them from the run and refuses them."""


def parse_args(argv: list[str] | None = None) -> tuple[argparse.Namespace, Any]:
    """Script flags by argparse, then the agent's config by tyro from the config dataclass
    (every field a flag, its docstring the help, the task's thesis settings the defaults)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    args, rest = script_parser().parse_known_args(argv)
    if args.help:
        print(__doc__ + "\n" + SCRIPT_FLAGS)
        rest = ["--help"]
    if args.resume:
        given = [a.split("=")[0] for a in argv if a.startswith("-")]
        fixed = [f for f in given if f in RUN_FLAGS]
        if rest or fixed:
            raise SystemExit(
                f"error: --resume continues a run with its own config; "
                f"{' '.join(fixed + rest)} cannot change it (only --episodes, --quiet, "
                f"--threads and --workers apply)"
            )
        return args, None
    if args.agent == "ddpg":
        from agents.ddpg import ZOO_CONFIGS, DDPGConfig

        default: Any = ZOO_CONFIGS.get(args.env, DDPGConfig())
        cls: Any = DDPGConfig
    elif args.agent in ("pilco", "deep_pilco"):
        from agents.deep_pilco import DeepPILCOConfig, deep_pilco_config
        from agents.pilco import PILCOConfig, pilco_config

        pilco = args.agent == "pilco"
        default = (pilco_config if pilco else deep_pilco_config)(args.env)
        if args.episodes is not None:  # in the config, so that a resumed run keeps it
            default = dataclasses.replace(default, episodes=args.episodes)
        cls = PILCOConfig if pilco else DeepPILCOConfig
    else:
        # without the incumbent check, the task's own settings of it go too (Task.config)
        off = {"keep_incumbent": False} if "--no-keep-incumbent" in rest else {}
        default = thesis_config(args.env, **off)
        if args.episodes is not None:
            default = default.replace(episodes=args.episodes)
        if default.reward_prior is None and any(a.startswith("--reward-prior.") for a in rest):
            default = default.replace(reward_prior={})  # a hand-set prior, from its flags
        cls = BPSConfig
    prog = f"train.py --agent {args.agent} --env {args.env}"
    if "--help" in rest or "-h" in rest:
        tyro.cli(cls, default=default, args=rest, prog=prog, config=(tyro.conf.AvoidSubcommands,))
    captured = io.StringIO()
    try:
        with contextlib.redirect_stderr(captured), contextlib.redirect_stdout(captured):
            config = tyro.cli(
                cls, default=default, args=rest, prog=prog, config=(tyro.conf.AvoidSubcommands,)
            )
    except SystemExit:
        raise SystemExit(f"error: {one_line(captured.getvalue())}") from None
    return args, config


def one_line(text: str) -> str:
    """tyro's boxed error message as one line (box drawing and the help pointer dropped)."""
    text = text.split("For full helptext")[0]
    text = re.sub(r"[\u2500-\u257f|+]+|-{3,}", " ", text)
    text = text.replace("Value error", "", 1) if "Error parsing" in text else text
    text = re.sub(r"\s+", " ", text).strip()
    text = text.replace("Unrecognized options Unrecognized options", "Unrecognized options")
    return f"{text} (see {Path(__file__).name} --help)"


def make_progress(quiet: bool, t0: float, generations: int | None = None):
    bar: list[tqdm] = []

    def progress(event: str, info: dict) -> None:
        # a signal whose KeyboardInterrupt Python swallowed (raised inside a weakref callback
        # or a destructor, where it is only reported as "Exception ignored") stops the run here
        if _INTERRUPTED:
            raise KeyboardInterrupt
        if quiet:
            return
        if event == "generation":  # a CMA-ES progress bar per epoch, on stderr
            if info["generation"] == 0:
                bar[:] = [
                    tqdm(
                        total=generations,
                        desc=f"epoch {info['episode'] + 1} CMA-ES",
                        leave=False,
                        unit="gen",
                        dynamic_ncols=True,
                    )
                ]
            if bar:
                bar[0].update(1)
                bar[0].set_postfix(best=f"{info['best']:.1f}", sigma=f"{info['sigma']:.2f}")
            return
        if event != "episode":
            return
        if bar:
            bar[0].close()
            bar.clear()
        parts = [f"episode {info['episode']:3d}", f"return {info['return']:9.2f}"]
        if "eval/mean_return" in info:
            parts.append(f"eval {info['eval/mean_return']:9.2f}")
        if "rollout/imagined_return_H" in info:
            parts.append(
                f"imagined(H) {info['rollout/imagined_return_H']:8.2f}"
                f" real(H) {info['rollout/real_return_H']:8.2f}"
            )
        parts.append(f"{time.perf_counter() - t0:6.1f}s")
        print("  ".join(parts), flush=True)

    return progress


_INTERRUPTED: list[int] = []  # the SIGINT/SIGTERM that came, in order


def _interrupt(signum, frame):  # Ctrl-C and SIGTERM alike; the last checkpoint stays valid
    _INTERRUPTED.append(signum)
    raise KeyboardInterrupt


def finish(agent, run_dir: Path, t0: float, quiet: bool) -> int:
    path = run_dir / "agent.pt"
    agent.save(path)
    reloaded = type(agent).load(path)
    # the agent's own evaluation, as in training: its episode length and (BPS) lockstep envs
    res = reloaded.evaluate(max(1, agent.config.eval_episodes))
    summary = {
        "run_dir": os.fspath(run_dir),
        "episodes": agent.num_episodes,
        "reloaded_eval_mean_return": res.mean,
        "wall_s": time.perf_counter() - t0,
    }
    (run_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    if not quiet:
        print(
            f"saved {path}; reloaded agent: eval mean return {res.mean:.2f} "
            f"over {len(res.returns)} episodes; {summary['wall_s']:.1f}s",
            flush=True,
        )
    return 0


def resumable_kinds() -> dict[str, type]:
    """The agent classes ``--resume`` continues, by the ``agent`` field of their checkpoints."""
    from agents.deep_pilco import DeepPILCOAgent
    from agents.pilco import PILCOAgent

    return {cls.__name__: cls for cls in (BayesPolicySearchAgent, PILCOAgent, DeepPILCOAgent)}


def resume(args: argparse.Namespace, t0: float) -> int:
    run_dir = Path(args.resume)
    if run_dir.is_file():
        raise SystemExit(f"error: --resume takes the run directory, not a file: {run_dir.parent}")
    config_file = run_dir / "config.json"
    run_env = json.loads(config_file.read_text()).get("env_id") if config_file.is_file() else None
    kinds = resumable_kinds()
    kind = None  # the agent class of the newest readable checkpoint
    for name in (persistence.CHECKPOINT_NAME, persistence.PREVIOUS_CHECKPOINT_NAME):
        try:
            state = persistence.read_checkpoint(run_dir / name)
            ckpt_env, ckpt_agent = state["env_id"], state["agent"]
        except (ValueError, FileNotFoundError, KeyError):
            continue
        if run_env is not None and ckpt_env != run_env:
            raise SystemExit(
                f"error: {run_dir} is a run of {run_env}, but its {name} is of {ckpt_env}: "
                f"not resuming"
            )
        if ckpt_agent not in kinds:
            raise SystemExit(
                f"error: {run_dir / name} is a {ckpt_agent} checkpoint; --resume continues "
                f"{', '.join(kinds)} runs"
            )
        if kind is not None and kinds[ckpt_agent] is not kind:
            raise SystemExit(
                f"error: {run_dir}'s checkpoints are of {kind.__name__} and {ckpt_agent}: "
                f"not resuming"
            )
        kind = kinds[ckpt_agent]
    kind = kind or BayesPolicySearchAgent  # nothing readable: its resume says why
    extra: dict[str, Any] = {}
    if kind is BayesPolicySearchAgent:
        extra = {"callback": make_progress(args.quiet, t0), "workers": args.workers}
    elif args.workers_given and args.workers != 1:
        raise SystemExit(
            f"error: --workers applies to bps runs; {run_dir} is a {kind.__name__} run"
        )
    try:
        agent = kind.resume(run_dir, tensorboard_log=run_dir, **extra)
    except (ValueError, FileNotFoundError) as exc:
        raise SystemExit(f"error: {exc}") from None
    if not args.quiet:
        print(f"resuming {run_dir} after episode {agent.num_episodes}", flush=True)
    return train_and_finish(agent, run_dir, t0, args.quiet, episodes=args.episodes)


def stopped(exc: BaseException) -> bool:
    """Whether ``exc`` ends the run as an interruption (then says so if it is not the
    KeyboardInterrupt itself). After a signal, whatever the interrupt turned into on its way out
    (a worker that a process-group SIGTERM stopped first, a library's own error) is the
    interruption too: checkpoint writes hold signals back, so the last checkpoint is whole."""
    if not (_INTERRUPTED or isinstance(exc, KeyboardInterrupt)):
        return False
    if not isinstance(exc, KeyboardInterrupt):
        text = (str(exc).splitlines() or [""])[0]
        print(f"while stopping: {type(exc).__name__}: {text}", file=sys.stderr)
    return True


def train_ddpg_and_finish(agent, run_dir: Path, config, episodes, quiet: bool) -> int:
    """Learn, save and reload a DDPG run; on Ctrl-C/SIGTERM exit 130 (it does not resume)."""
    from agents.ddpg import DDPGAgent

    try:
        agent.learn(episodes=episodes)
    except BaseException as exc:
        if not stopped(exc):
            raise
        print(
            f"interrupted; DDPG runs do not resume (its TensorBoard events so far are in "
            f"{run_dir})",
            file=sys.stderr,
        )
        return 130
    path = run_dir / "agent.zip"
    agent.save(path)
    reloaded = DDPGAgent.load(path, config=config)
    res = reloaded.evaluate(max(1, config.eval_episodes))
    if not quiet:
        print(f"saved {path}; reloaded agent: eval mean return {res.mean:.2f}", flush=True)
    return 0


def train_and_finish(agent, run_dir: Path, t0: float, quiet: bool, episodes=None) -> int:
    """Learn with a checkpoint after every episode; on Ctrl-C/SIGTERM keep the last one."""
    try:
        agent.learn(episodes, checkpoint_dir=run_dir)
        if _INTERRUPTED:  # the signal's KeyboardInterrupt was swallowed after the last callback
            raise KeyboardInterrupt
    except BaseException as exc:
        if not stopped(exc):
            raise
        script = Path(__file__).resolve()
        print(
            f"interrupted; continue with: {sys.executable} {script} --resume {run_dir}",
            file=sys.stderr,
        )
        return 130
    return finish(agent, run_dir, t0, quiet)


def new_run_dir(logdir: Path, stem: str) -> Path:
    """A fresh run directory under ``logdir`` (``stem``, or ``stem-1``, ... if taken)."""
    if logdir.exists() and not logdir.is_dir():
        raise SystemExit(f"error: --logdir {logdir} is a file, not a directory")
    try:
        logdir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise SystemExit(f"error: cannot create --logdir {logdir}: {exc.strerror}") from None
    if not os.access(logdir, os.W_OK):
        raise SystemExit(f"error: --logdir {logdir} is not writable; pick another with --logdir")
    for k in range(10_000):
        run_dir = logdir / (stem if k == 0 else f"{stem}-{k}")
        try:
            run_dir.mkdir()
            return run_dir
        except FileExistsError:
            continue
        except OSError as exc:
            raise SystemExit(
                f"error: cannot create a run directory in {logdir}: {exc.strerror}"
            ) from None
    raise SystemExit(f"error: no free run directory name for {stem} in {logdir}")


def main(argv: list[str] | None = None) -> int:
    try:
        args, config = parse_args(argv)
    except ValueError as exc:  # the config's own validation, one line
        raise SystemExit(f"error: {exc}") from None
    for flag in ("threads", "workers"):
        if getattr(args, flag) is not None and getattr(args, flag) < 1:
            raise SystemExit(f"error: --{flag} must be >= 1, received {getattr(args, flag)}")
    if args.workers not in (None, 1) and args.agent != "bps" and not args.resume:
        raise SystemExit(f"error: --workers applies to --agent bps, not {args.agent}")
    args.workers_given = args.workers is not None
    # threads and workers decide the round-off, so a resumed run takes its own (run.json)
    recorded = {}
    if args.resume and (Path(args.resume) / RUN_FILE).is_file():
        recorded = json.loads((Path(args.resume) / RUN_FILE).read_text())
    if args.threads is None:
        args.threads = int(recorded.get("threads", 1))
    if args.workers is None:  # a single run: both cores of a laptop (sweeps use 1 each)
        default = min(2, os.cpu_count() or 1) if args.agent == "bps" else 1
        args.workers = int(recorded.get("workers", 1 if args.resume else default))
    torch.set_num_threads(args.threads)
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, _interrupt)
    t0 = time.perf_counter()
    if args.resume:
        return resume(args, t0)
    try:
        make_env(args.env).close()  # a clear error for a bad id before anything is written
    except (ValueError, ImportError) as exc:
        raise SystemExit(f"error: {exc}") from None
    run_dir = new_run_dir(
        Path(args.logdir), f"{args.env}__{args.agent}__{args.seed}__{int(time.time())}"
    )
    generations = getattr(getattr(config, "cmaes", None), "generations", None)
    progress = make_progress(args.quiet, t0, generations)
    try:
        if args.agent in ("pilco", "deep_pilco"):
            from agents.deep_pilco import DeepPILCOAgent
            from agents.pilco import PILCOAgent

            kind = PILCOAgent if args.agent == "pilco" else DeepPILCOAgent
            agent = kind(
                args.env, config, seed=args.seed, device=args.device, tensorboard_log=run_dir
            )
        elif args.agent == "ddpg":
            from agents.ddpg import DDPGAgent

            agent = DDPGAgent(
                args.env, config, seed=args.seed, device=args.device, tensorboard_log=run_dir,
                callback=progress,
            )  # fmt: skip
        else:
            agent = BayesPolicySearchAgent(
                args.env, config, seed=args.seed, device=args.device, tensorboard_log=run_dir,
                callback=progress, workers=args.workers,
            )  # fmt: skip
    except (ValueError, ImportError) as exc:
        shutil.rmtree(run_dir, ignore_errors=True)  # nothing was trained: leave no orphan
        raise SystemExit(f"error: {exc}") from None
    (run_dir / "config.json").write_text(json.dumps(dataclasses.asdict(agent.config), indent=2))
    (run_dir / RUN_FILE).write_text(json.dumps({"threads": args.threads, "workers": args.workers}))
    if not args.quiet:
        print(f"run dir {run_dir}", flush=True)
    if args.agent == "ddpg":
        return train_ddpg_and_finish(agent, run_dir, config, args.episodes, args.quiet)
    return train_and_finish(agent, run_dir, t0, args.quiet)


if __name__ == "__main__":
    raise SystemExit(main())
