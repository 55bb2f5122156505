"""Compare agents over seeds on one env through the shared harness (thesis Fig. 4.9 style).

    python scripts/compare.py --env Pendulum-v1 --agents bps ddpg --seeds 0 1 2 \
        --episodes 10 --out results/compare_pendulum

Writes ``OUT/runs.csv`` (agent, seed, episode, env_steps, return, eval_mean_return, wall_s:
one row per real training episode) and ``OUT/returns.png`` (mean and std band of the training
episode return against episodes, one line per agent). Each (agent, seed) runs in its own
process with one torch thread, never more workers than cores by default; a finished
(agent, seed) found in ``OUT/runs.csv`` is not rerun. ``--steps-budget N`` lets DDPG run N env
steps (e.g. its zoo budget) instead of ``--episodes`` episodes.
"""

from __future__ import annotations

import argparse
import csv
import multiprocessing as mp
import os
import sys
import time
import traceback
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

AGENTS = ("bps", "ddpg")
COLUMNS = ("agent", "seed", "episode", "env_steps", "return", "eval_mean_return", "wall_s")


def run_one(job: tuple[str, str, int, int, int | None]) -> tuple[str, int, list[dict] | str]:
    agent_name, env_id, seed, episodes, steps_budget = job
    try:
        import torch

        torch.set_num_threads(1)
        t0 = time.perf_counter()
        if agent_name == "bps":
            from agents.bps import BayesPolicySearchAgent
            from bayes_policy_search import thesis_config

            agent = BayesPolicySearchAgent(
                env_id, thesis_config(env_id, episodes=episodes), seed=seed
            ).learn()
            steps = 0
            rows = []
            for h in agent.history:
                steps += h["steps"]
                rows.append(
                    {
                        "episode": h["episode"],
                        "env_steps": steps,
                        "return": h["return"],
                        "eval_mean_return": h.get("eval/mean_return", ""),
                    }
                )
        else:
            from agents.ddpg import DDPGAgent

            agent = DDPGAgent(env_id, seed=seed)
            if steps_budget:
                agent.learn(total_timesteps=steps_budget)
            else:
                agent.learn(episodes=episodes)
            rows = [
                {
                    "episode": h["episode"],
                    "env_steps": h["env_steps"],
                    "return": h["return"],
                    "eval_mean_return": h.get("eval/mean_return", ""),
                }
                for h in agent.history
            ]
        wall = time.perf_counter() - t0
        for r in rows:
            r.update(agent=agent_name, seed=seed, wall_s=round(wall, 1))
        return agent_name, seed, rows
    except Exception:  # reported with its (agent, seed); finished runs are kept
        return agent_name, seed, traceback.format_exc()


def plot(csv_path: Path, png_path: Path, env_id: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    data: dict[str, dict[int, dict[int, float]]] = {}
    with csv_path.open() as f:
        for row in csv.DictReader(f):
            data.setdefault(row["agent"], {}).setdefault(int(row["seed"]), {})[
                int(row["episode"])
            ] = float(row["return"])
    fig, ax = plt.subplots(figsize=(6, 4))
    for agent, seeds in sorted(data.items()):
        n = min(max(s) for s in seeds.values())
        eps = np.arange(1, n + 1)
        m = np.array([[seeds[s].get(e, np.nan) for e in eps] for s in seeds])
        mean, std = np.nanmean(m, 0), np.nanstd(m, 0)
        ax.plot(eps, mean, label=f"{agent} ({len(seeds)} seeds)")
        ax.fill_between(eps, mean - std, mean + std, alpha=0.25)
    ax.set_xlabel("real episode")
    ax.set_ylabel("episode return")
    ax.set_title(f"{env_id}\ntraining episode return, mean and std over seeds", fontsize=10)
    ax.legend()
    fig.tight_layout()
    fig.savefig(png_path, dpi=100)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--env", default="Pendulum-v1")
    p.add_argument("--agents", nargs="+", default=["bps", "ddpg"])
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--steps-budget", type=int, default=None)
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    p.add_argument("--out", required=True)
    args = p.parse_args(argv)
    bad = [a for a in args.agents if a not in AGENTS]
    if bad:
        p.error(f"unknown agent(s) {bad}; choose from {list(AGENTS)}")
    if not args.seeds:
        p.error("--seeds must name at least one seed")
    if args.episodes < 1 or (args.steps_budget is not None and args.steps_budget < 1):
        p.error("--episodes and --steps-budget must be >= 1")
    if args.workers < 1:
        p.error("--workers must be >= 1")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        p.error(f"--out {out} exists and is not a directory")
    out.mkdir(parents=True, exist_ok=True)
    csv_path = out / "runs.csv"
    done = set()
    if csv_path.exists():
        with csv_path.open() as f:
            done = {(r["agent"], int(r["seed"])) for r in csv.DictReader(f)}
    else:
        with csv_path.open("w", newline="") as f:
            csv.writer(f).writerow(COLUMNS)
    jobs = [
        (a, args.env, s, args.episodes, args.steps_budget if a == "ddpg" else None)
        for a in args.agents
        for s in args.seeds
        if (a, s) not in done
    ]
    failed = []
    if jobs:
        workers = min(args.workers, len(jobs))
        with mp.get_context("spawn").Pool(workers) as pool:
            for agent, seed, rows in pool.imap_unordered(run_one, jobs):
                if isinstance(rows, str):
                    failed.append((agent, seed))
                    print(f"FAILED ({agent}, seed {seed}):\n{rows}", file=sys.stderr, flush=True)
                    continue
                with csv_path.open("a", newline="") as f:
                    w = csv.DictWriter(f, fieldnames=COLUMNS)
                    w.writerows(rows)
                print(
                    f"finished ({agent}, seed {seed}): {len(rows)} episodes, {rows[-1]['wall_s']}s",
                    flush=True,
                )
    plot(csv_path, out / "returns.png", args.env)
    print(f"wrote {csv_path} and {out / 'returns.png'}")
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
