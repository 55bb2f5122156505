"""Train Bayesian policy search on a gymnasium task.

    python scripts/train.py --env Pendulum-v1
    python scripts/train.py --env MountainCarContinuous-v0 --episodes 3 --reward known

Each run gets its own directory ``{logdir}/{env}__bps__{seed}__{time}`` with ``config.json``,
the TensorBoard events (``tensorboard --logdir runs``) and the final agent ``agent.pt``, which
is reloaded and evaluated once at the end to prove the checkpoint.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import time
from pathlib import Path

import torch
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from agents.bps import BayesPolicySearchAgent
from bayes_policy_search.config import thesis_config
from bayes_policy_search.envs import make_env
from bayes_policy_search.evaluation import evaluate


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--env", default="Pendulum-v1", help="gymnasium id (default Pendulum-v1)")
    p.add_argument(
        "--agent",
        choices=["bps", "ddpg"],
        default="bps",
        help="bps: Bayesian policy search (default); ddpg: the SB3 baseline with "
        "rl-baselines3-zoo settings (flags that do not apply are ignored)",
    )
    p.add_argument("--episodes", type=int, help="real episodes in total, the random one included")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--logdir", default="runs", help="parent directory of run directories")
    p.add_argument("--device", default="cpu", help="device of the rollouts (cpu, cuda)")
    p.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch CPU threads (default 1: on small shared machines 2 threads were "
        "seen to run much slower; see BENCHMARKS.md)",
    )
    p.add_argument("--horizon", type=int, help="H, imagined steps")
    p.add_argument("--particles", type=int, help="P, Monte Carlo particles")
    p.add_argument("--features", type=int, help="D, random features per dynamics output")
    p.add_argument("--reward-features", type=int, help="D of the learned reward model")
    p.add_argument("--popsize", type=int, help="CMA-ES population size")
    p.add_argument("--generations", type=int, help="CMA-ES generations per epoch")
    p.add_argument("--sigma0", type=float, help="CMA-ES initial step size")
    p.add_argument(
        "--no-belief-tracking",
        action="store_true",
        help="do not update particle posteriors in rollouts (thesis 'sans hyperstate')",
    )
    p.add_argument("--no-belief-input", action="store_true", help="policy sees the state only")
    p.add_argument("--reward", choices=["learned", "known"], help="reward model (default learned)")
    p.add_argument(
        "--rollout-dtype",
        choices=["float32", "float64"],
        help="dtype of the belief histories in imagined rollouts (default float64)",
    )
    p.add_argument(
        "--reward-prior-check",
        type=float,
        metavar="K",
        help="with a hand-set reward prior (MountainCar): fit the reward hyperparameters by "
        "LML once an observed reward lies more than K predictive sds from it (default 5)",
    )
    p.add_argument(
        "--no-reward-prior-check",
        action="store_true",
        help="keep a hand-set reward prior whatever the data (the thesis's seed code)",
    )
    p.add_argument(
        "--imagined-termination",
        action="store_true",
        help="end imagined particles at the env's known termination (e.g. MountainCar's goal)",
    )
    p.add_argument(
        "--visited-starts",
        type=float,
        help="fraction of imagined start states drawn from visited real states (default 0)",
    )
    p.add_argument(
        "--keep-incumbent",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="keep the previous policy where CMA-ES's choice scores lower on fresh imagined "
        "rollouts (default: the env's config)",
    )
    p.add_argument(
        "--incumbent-horizon",
        type=int,
        help="imagined steps of that check (default: the env's config, else --horizon)",
    )
    p.add_argument(
        "--restarts",
        type=int,
        help="extra CMA-ES searches per epoch from fresh weights, the best judged like the "
        "incumbent (default: the env's config)",
    )
    p.add_argument("--eval-episodes", type=int, help="evaluation episodes after each episode")
    p.add_argument("--quiet", action="store_true", help="no console progress")
    p.add_argument(
        "--resume",
        metavar="RUN_DIR",
        help="continue the run in RUN_DIR from its last checkpoint (its own config; "
        "other flags but --quiet/--threads are ignored)",
    )
    return p.parse_args(argv)


def build_config(args: argparse.Namespace):
    overrides = {
        "episodes": args.episodes,
        "horizon": args.horizon,
        "particles": args.particles,
        "features": args.features,
        "reward_features": args.reward_features,
        "reward": args.reward,
        "rollout_dtype": args.rollout_dtype,
        "visited_starts": args.visited_starts,
        "imagined_termination": True if args.imagined_termination else None,
        "keep_incumbent": args.keep_incumbent,
        "incumbent_horizon": args.incumbent_horizon,
        "restarts": args.restarts,
        "eval_episodes": args.eval_episodes,
    }
    overrides = {k: v for k, v in overrides.items() if v is not None}
    if args.no_belief_tracking:
        overrides["belief_tracking"] = False
    if args.no_belief_input:
        overrides["belief_input"] = False
    if args.reward_prior_check is not None and args.no_reward_prior_check:
        raise ValueError("--reward-prior-check and --no-reward-prior-check exclude each other")
    if args.reward_prior_check is not None:
        overrides["reward_prior_check"] = args.reward_prior_check
    if args.no_reward_prior_check:
        overrides["reward_prior_check"] = None
    config = thesis_config(args.env, **overrides)
    cm = {"popsize": args.popsize, "generations": args.generations, "sigma0": args.sigma0}
    cm = {k: v for k, v in cm.items() if v is not None}
    if cm:
        config = config.replace(cmaes=type(config.cmaes)(**{**config.cmaes.__dict__, **cm}))
    return config


def make_progress(quiet: bool, t0: float, generations: int | None = None):
    bar: list[tqdm] = []

    def progress(event: str, info: dict) -> None:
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


def _terminate(signum, frame):  # SIGTERM: stop like Ctrl-C; the last checkpoint stays valid
    raise KeyboardInterrupt


def finish(agent, run_dir: Path, t0: float, quiet: bool) -> int:
    path = run_dir / "agent.pt"
    agent.save(path)
    reloaded = BayesPolicySearchAgent.load(path)
    res = evaluate(reloaded, reloaded.env, episodes=max(1, agent.config.eval_episodes))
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


def resume(args: argparse.Namespace, t0: float) -> int:
    run_dir = Path(args.resume)
    try:
        agent = BayesPolicySearchAgent.resume(
            run_dir, tensorboard_log=run_dir, callback=make_progress(args.quiet, t0)
        )
    except (ValueError, FileNotFoundError) as exc:
        raise SystemExit(f"error: {exc}") from None
    if not args.quiet:
        print(f"resuming {run_dir} after episode {agent.num_episodes}", flush=True)
    return train_and_finish(agent, run_dir, t0, args.quiet)


def train_and_finish(agent, run_dir: Path, t0: float, quiet: bool) -> int:
    """Learn with a checkpoint after every episode; on Ctrl-C/SIGTERM keep the last one."""
    try:
        agent.learn(checkpoint_dir=run_dir)
    except KeyboardInterrupt:
        print(f"interrupted; continue with --resume {run_dir}", file=sys.stderr)
        return 130
    return finish(agent, run_dir, t0, quiet)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.threads < 1:
        raise SystemExit(f"--threads must be >= 1, received {args.threads}")
    torch.set_num_threads(args.threads)
    try:
        config = build_config(args)
    except ValueError as exc:
        raise SystemExit(f"error: {exc}") from None
    signal.signal(signal.SIGTERM, _terminate)
    t0 = time.perf_counter()
    if args.resume:
        return resume(args, t0)
    try:
        make_env(args.env).close()  # a clear error for a bad id before anything is written
    except (ValueError, ImportError) as exc:
        raise SystemExit(f"error: {exc}") from None
    run_dir = Path(args.logdir) / f"{args.env}__{args.agent}__{args.seed}__{int(time.time())}"
    run_dir.mkdir(parents=True, exist_ok=False)
    (run_dir / "config.json").write_text(config.to_json())

    progress = make_progress(args.quiet, t0, config.cmaes.generations)

    if args.agent == "ddpg":
        from agents.ddpg import DDPGAgent

        agent = DDPGAgent(
            args.env,
            seed=args.seed,
            device=args.device,
            tensorboard_log=run_dir,
            callback=progress,
        )
        (run_dir / "config.json").write_text(
            json.dumps(agent.config.__dict__, indent=2, default=list)
        )
        if not args.quiet:
            print(f"run dir {run_dir}", flush=True)
        agent.learn(episodes=args.episodes)
        path = run_dir / "agent"
        agent.save(path)
        reloaded = DDPGAgent.load(path)
    else:
        try:
            agent = BayesPolicySearchAgent(
                args.env,
                config,
                seed=args.seed,
                device=args.device,
                tensorboard_log=run_dir,
                callback=progress,
            )
        except ValueError as exc:
            raise SystemExit(f"error: {exc}") from None
        if not args.quiet:
            print(f"run dir {run_dir}", flush=True)
        return train_and_finish(agent, run_dir, t0, args.quiet)
    res = evaluate(reloaded, reloaded.env, episodes=max(1, config.eval_episodes))
    if not args.quiet:
        print(f"saved {path}; reloaded agent: eval mean return {res.mean:.2f}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
