"""Check a learning target over several seeds: episodes to reach a return, and whether it holds.

    python scripts/check_targets.py --env Pendulum-v1 --threshold -200 --episodes 8 \
        --seeds 0 1 2 3 4 --out results/pendulum.jsonl

Every seed trains one agent (one torch thread per worker, at most one worker per core) and
logs the evaluation mean return (10 fixed-seed episodes) after every real episode. The table
gives, per seed, the first episode whose evaluation reaches the threshold and whether every
later evaluation stays at or above it. Finished seeds already in --out are not rerun.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import multiprocessing as mp
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def run_seed(job: tuple[str, int, int, dict]) -> dict:
    env_id, seed, episodes, overrides = job
    import torch

    torch.set_num_threads(1)
    from agents.bps import BayesPolicySearchAgent
    from bayes_policy_search.config import CMAESConfig, RewardPrior, thesis_config

    t0 = time.perf_counter()
    kwargs = dict(overrides)
    if isinstance(kwargs.get("cmaes"), dict):  # --set 'cmaes={"generations": 150}'
        kwargs["cmaes"] = CMAESConfig(**kwargs["cmaes"])
    if isinstance(kwargs.get("reward_prior"), dict):  # --set 'reward_prior={"prior_std": 50}'
        base = thesis_config(env_id).reward_prior or RewardPrior()
        kwargs["reward_prior"] = dataclasses.replace(base, **kwargs["reward_prior"])
    config = thesis_config(env_id, episodes=episodes, **kwargs)
    agent = BayesPolicySearchAgent(env_id, config, seed=seed).learn()
    keys = (
        "return",
        "eval/mean_return",
        "rollout/imagined_return_H",
        "rollout/real_return_H",
        "cmaes/float64_reruns",
        "cmaes/kept_incumbent",
        "cmaes/incumbent_return",
        "cmaes/candidate_return",
        "cmaes/incumbent_diff_se",
        "cmaes/took_restart",
        "cmaes/warm_search_return",
        "cmaes/best_restart_return",
    )
    return {
        "env": env_id,
        "seed": seed,
        "overrides": overrides,
        "episodes": [{k: h.get(k) for k in ("episode", *keys)} for h in agent.history],
        "wall_s": time.perf_counter() - t0,
    }


def summarise(row: dict, threshold: float) -> tuple[int | None, bool]:
    evals = [e["eval/mean_return"] for e in row["episodes"]]
    first = next((i for i, v in enumerate(evals) if v >= threshold), None)
    if first is None:
        return None, False
    return first + 1, all(v >= threshold for v in evals[first:])


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--env", default="Pendulum-v1")
    p.add_argument("--threshold", type=float, default=-200.0)
    p.add_argument("--episodes", type=int, default=8)
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    p.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    p.add_argument(
        "--set",
        nargs="*",
        default=[],
        metavar="FIELD=JSON",
        help="config overrides, e.g. reward='\"known\"' belief_tracking=false",
    )
    p.add_argument("--out", required=True)
    args = p.parse_args()
    if not args.seeds:
        raise SystemExit("error: --seeds must name at least one seed")
    overrides = {}
    for item in args.set:
        k, _, v = item.partition("=")
        overrides[k] = json.loads(v)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    done = {}
    if out.exists():
        for line in out.read_text().splitlines():
            row = json.loads(line)
            if row["env"] == args.env and row["overrides"] == overrides:
                done[row["seed"]] = row
    jobs = [(args.env, s, args.episodes, overrides) for s in args.seeds if s not in done]
    workers = max(1, min(args.workers, len(jobs), os.cpu_count() or 1))
    if jobs:
        with mp.get_context("spawn").Pool(workers) as pool:
            for row in pool.imap_unordered(run_seed, jobs):
                done[row["seed"]] = row
                with out.open("a") as f:
                    f.write(json.dumps(row) + "\n")
                print(f"seed {row['seed']} finished in {row['wall_s']:.0f}s", flush=True)
    print(f"\n{args.env}, threshold {args.threshold}, overrides {overrides}")
    print("| seed | eval mean return per episode | first episode >= threshold | stays | wall s |")
    print("|---|---|---|---|---|")
    for s in args.seeds:
        row = done[s]
        evals = " ".join(f"{e['eval/mean_return']:.0f}" for e in row["episodes"])
        first, stays = summarise(row, args.threshold)
        print(
            f"| {s} | {evals} | {first if first else '-'} | {'yes' if stays else 'no'} "
            f"| {row['wall_s']:.0f} |"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
