"""Benchmarks (timings belong here, never in tests). Medians of repeated runs after warm-up.

    python scripts/bench.py blr --threads 1          # fit, rank-one update vs refactorisation
    python scripts/bench.py generation --threads 1   # ms per CMA-ES generation vs a reference
    python scripts/bench.py memory                   # peak memory of one generation
    python scripts/bench.py scaling --threads 1      # time vs C x P, H, D; docs/scaling.png
    python scripts/bench.py breakdown --threads 1    # where a generation spends its time
    python scripts/bench.py reward --threads 1       # the learned reward's cost against the known
    python scripts/bench.py evaluation --threads 1   # evaluation episodes, lockstep vs not
    python scripts/bench.py pilco --threads 1        # PILCO's exact GP: time against data size
    python scripts/bench.py workers --threads 1      # a generation over 2 processes vs 1
    python scripts/bench.py searches --threads 1     # an epoch's searches side by side
    python scripts/bench.py quickstart --repeats 3   # the README's quickstart, wall seconds
    python scripts/bench.py ended --threads 1 --envs InvertedPendulumBulletEnv-v0
                                                     # skipping ended particles' histories
    python scripts/bench.py report                   # BENCHMARKS.md from results/bench/*.md

``generation`` times the fitness of one CMA-ES population on models fitted to one random
episode of the env, with belief tracking on and off, beside a reference that does what the
seed code did: one particle at a time, in NumPy, a rank-one (Sherman-Morrison) update of that
particle's inverse precision per step. Both use the same start states and normal draws, and the
script prints the largest fitness difference between them.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import math
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bayes_policy_search.models import BLRRegressor, blr
from bayes_policy_search.rows import cpu

DEFAULT_ENVS = ["Pendulum-v1", "MountainCarContinuous-v0"]


def median_time(fn, repeats: int, warmup: int = 2) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def bench_blr(args: argparse.Namespace) -> None:
    g = torch.Generator().manual_seed(0)
    print("| what | D | dtype | median ms |")
    print("|---|---|---|---|")
    x = torch.randn(600, 4, generator=g, dtype=torch.float64)
    y = torch.sin(x[:, :3]) + 0.1 * torch.randn(600, 3, generator=g, dtype=torch.float64)
    for D in (50, 150, 256):

        def fit(D=D):
            BLRRegressor(4, 3, D).fit(x, y, iterations=100)

        print(
            f"| LML fit, N=600, 3 outputs, L-BFGS <= 100 it | {D} | float64 | "
            f"{1e3 * median_time(fit, args.repeats, 1):.1f} |"
        )
    B = 480
    for dtype in (torch.float32, torch.float64):
        for D in (50, 100, 256, 512):
            a = torch.randn(B, D, D, generator=g, dtype=torch.float64) / math.sqrt(D)
            A = (a @ a.transpose(-1, -2) + torch.eye(D, dtype=torch.float64)).to(dtype)
            L = torch.linalg.cholesky(A)
            phi = torch.randn(B, D, generator=g, dtype=torch.float64).to(dtype)
            upd = median_time(
                lambda L=L, phi=phi: blr.cholesky_rank_one_update(L, phi), args.repeats
            )
            ref = median_time(
                lambda A=A, phi=phi: torch.linalg.cholesky(
                    A + phi.unsqueeze(-1) * phi.unsqueeze(-2)
                ),
                args.repeats,
            )
            name = str(dtype).removeprefix("torch.")
            print(f"| rank-one Cholesky update, batch {B} | {D} | {name} | {1e3 * upd:.2f} |")
            print(
                f"| refactorisation (cholesky of A + phi phi^T), batch {B} | {D} | {name} | "
                f"{1e3 * ref:.2f} |"
            )


def reference_fitness(agent, theta: torch.Tensor, s0: torch.Tensor, noise) -> float:
    """The seed code's way: one particle at a time, NumPy, Sherman-Morrison per step."""
    eng = agent.world.rollout_engine(agent.policy, agent.config.horizon, agent.device)
    policy_theta = theta.detach().clone()
    saved = agent.policy.get_flat().detach().clone()
    agent.policy.set_flat(policy_theta)
    models = agent.world.models()
    prep = []
    for m in models:
        post = m.posterior
        ainv = torch.cholesky_inverse(post.chol).numpy()  # (G, D, D)
        w0 = blr.posterior_mean(post).numpy()  # (G, D, M)
        freq = m.features.scaled_frequencies().detach().numpy()  # (G, D, in)
        phase = m.features.phase.numpy()
        amp = (m.features.signal_std.detach() * math.sqrt(2.0 / m.num_features)).numpy()
        lin = m.linear_scale.detach().numpy() if m.linear else None  # the linear features' factor
        prep.append((m, ainv, w0, freq, phase, amp, m.noise_var.detach().numpy(), lin))
    total = 0.0
    H = eng.horizon
    for p in range(s0.shape[0]):
        state = [(ainv.copy(), w0.copy()) for (_, ainv, w0, *_rest) in prep]
        s = s0[p].numpy().copy()
        s_next = s
        ret, alive = 0.0, 1.0
        for t in range(H):
            e = None
            if agent.world.embedding is not None:
                emb = agent.world.embedding
                pre = np.zeros(emb.dim)
                for i, (_m, a0, w0, *_r) in enumerate(prep):
                    ainv, w = state[i]
                    if emb.include_mean[i]:  # the agent's embedding: the dynamics' shift only
                        pre += (w - w0).reshape(-1) @ emb.mean_proj[i].numpy()
                    dirs = emb.cov_dirs[i].numpy()  # (G, D, K)
                    red = np.einsum("gdk,gde,gek->gk", dirs, a0 - ainv, dirs)
                    red /= np.trace(a0, axis1=-2, axis2=-1)[:, None]
                    pre += red.reshape(-1) @ emb.cov_proj[i].numpy()
                e = torch.as_tensor(np.tanh(pre))
            with torch.no_grad():
                a = agent.policy(torch.as_tensor(s), e).numpy()
            x = np.concatenate([s, a])
            outs = []
            for i, (m, _a0, _w, freq, phase, amp, nv, lin) in enumerate(prep):
                xi = (
                    x
                    if (i == 0 or agent.config.reward_inputs == "sa")
                    else np.concatenate([x, s_next])
                )
                xn = (xi - m.x_mean.numpy()) / m.x_std.numpy()
                ainv, w = state[i]
                eps = (noise.dynamics if i == 0 else noise.reward)[t, :, p].numpy()  # (G, M)
                ys = []
                for gi in range(m.num_groups):
                    phi = amp[gi] * np.cos(freq[gi] @ xn + phase[gi])
                    if lin is not None:
                        phi = np.concatenate([phi, lin[gi] * xn])
                    g = ainv[gi] @ phi
                    q = max(float(phi @ g), 0.0)
                    mean = phi @ w[gi]
                    y = mean + math.sqrt(nv[gi] * (1 + q)) * eps[gi]
                    if i == 1 and not agent.config.sample_reward:
                        y = mean
                    if agent.config.belief_tracking:
                        w[gi] = w[gi] + np.outer(g / (1 + q), y - mean)
                        ainv[gi] = ainv[gi] - np.outer(g, g) / (1 + q)
                    ys.append(y)
                y = np.concatenate(ys) if m.shared_covariance is False else ys[0]
                out = m.outputs(torch.as_tensor(xi), torch.as_tensor(y)).numpy()
                outs.append(out)
                if i == 0:
                    s_next = np.clip(out, eng.state_low.numpy(), eng.state_high.numpy())
            r = (
                float(outs[1][0])
                if len(outs) > 1
                else float(
                    agent.reward_fn(torch.as_tensor(s), torch.as_tensor(a), torch.as_tensor(s_next))
                )
            )
            if eng.terminal_fn is not None:  # no reward after the ending step; its bonus
                ts = [torch.as_tensor(v)[None] for v in (s, a, s_next)]
                end = alive * float(eng.terminal_fn(*ts)[0])
                r *= alive
                if eng.terminal_bonus is not None:
                    mean, var = eng.terminal_bonus
                    r += end * (mean + math.sqrt(var) * float(noise.terminal[p]))
                alive -= end
            ret += agent.config.gamma**t * r
            s = s_next
        total += ret
    agent.policy.set_flat(saved)
    return total / s0.shape[0]


def history_bytes(agent, C: int, P: int, H: int, itemsize: int) -> int:
    """Bytes of belief history a generation must read: step t reads the t earlier rows of
    every tracked model once (the fused kernel; the torch ops read them twice),
    ``B sum_t t sum_models G D``."""
    models = agent.world.models()
    width = sum(m.num_groups * m.feature_dim for m in models)
    return C * P * width * itemsize * (H * (H - 1) // 2)


def stream_bandwidth(nbytes: int, dtype: torch.dtype, repeats: int) -> float:
    """GB/s of a plain read (``sum``) of a buffer of ``nbytes``: the ceiling for the history
    products on this machine, measured in the same run."""
    x = torch.ones(max(1, nbytes // torch.tensor([], dtype=dtype).element_size()), dtype=dtype)
    return nbytes / median_time(lambda: x.sum(), repeats) / 1e9


def fitted_population(env_id: str, **overrides):
    """An agent of ``env_id``'s thesis settings (with ``overrides``) fitted on one random
    episode, a generator, one CMA-ES population of random weights and start states."""
    from agents.bps import BayesPolicySearchAgent
    from bayes_policy_search import thesis_config

    cfg = thesis_config(env_id, episodes=1, eval_episodes=0, **overrides)
    agent = BayesPolicySearchAgent(env_id, cfg, seed=0).learn()
    agent.world.fit()
    gen = torch.Generator().manual_seed(1)
    C, P = cfg.cmaes.popsize, cfg.particles
    thetas = torch.randn(C, agent.policy.num_params, generator=gen, dtype=torch.float64)
    return agent, gen, thetas, agent.world.sample_start_states(P, agent.rollout_generator)


def bench_generation(args: argparse.Namespace) -> None:
    from bayes_policy_search import kernels

    kernels.warm_up()  # numba compiles on first use; not inside a timed generation
    print(
        "| env | C x P x H | tracking | history kernel | rollout dtype | engine ms / generation "
        "| reference ms / generation (from candidates timed) | ratio | max fitness diff to "
        "reference |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    floors = []
    for env_id in args.envs:
        for tracking in (True, False):
            agent, gen, thetas, s0 = fitted_population(env_id, belief_tracking=tracking)
            cfg = agent.config
            C, P, H = cfg.cmaes.popsize, cfg.particles, cfg.horizon
            # with tracking off there is no history, so no kernel to choose
            kernel_names = ("fused", "torch") if tracking else ("-",)
            engines = {}
            for kernel in kernel_names:
                for name in ("float64", "float32"):
                    eng = agent.world.rollout_engine(
                        agent.policy, agent.config.horizon, agent.device
                    )
                    eng.dtype = getattr(torch, name)
                    eng.kernel = "auto" if kernel == "-" else kernel
                    engines[(kernel, name)] = eng
            noise = next(iter(engines.values())).draw_noise(P, gen)
            # interleave the variants so that machine noise hits all alike
            times: dict[tuple[str, str], list[float]] = {k: [] for k in engines}
            for e in engines.values():
                e.evaluate(thetas, s0, noise)
            for _ in range(args.repeats):
                for k, e in engines.items():
                    t0 = time.perf_counter()
                    e.evaluate(thetas, s0, noise)
                    times[k].append(time.perf_counter() - t0)
            n_ref = min(args.reference_candidates, C)
            t0 = time.perf_counter()
            ref = [reference_fitness(agent, thetas[c], s0, noise) for c in range(n_ref)]
            ref_ms = 1e3 * (time.perf_counter() - t0) / n_ref * C
            for (kernel, name), e in engines.items():
                fit = e.evaluate(thetas, s0, noise).returns
                ms = 1e3 * statistics.median(times[(kernel, name)])
                diff = max(abs(float(fit[c]) - ref[c]) for c in range(n_ref))
                print(
                    f"| {env_id} | {C} x {P} x {H} | {'on' if tracking else 'off'} | {kernel} | "
                    f"{name} | {ms:.1f} | {ref_ms:.0f} ({n_ref}) | {ref_ms / ms:.0f}x | "
                    f"{diff:.2e} |"
                )
            if tracking:
                for name in ("float64", "float32"):
                    itemsize = torch.tensor([], dtype=getattr(torch, name)).element_size()
                    nbytes = history_bytes(agent, C, P, H, itemsize)
                    # a buffer the size of the whole history: what one step's reads come from
                    whole = nbytes * 2 // (H - 1)
                    gbs = stream_bandwidth(whole, getattr(torch, name), 5 * args.repeats)
                    floors.append((env_id, name, nbytes, whole, gbs))
    print(
        "\nHistory reads (tracking on, each row once per step, as the fused kernel reads them) "
        "against the read bandwidth of a buffer the size of the whole history, measured in the "
        "same run: the time no implementation of exact per-particle tracking in this layout can "
        "beat."
    )
    print("| env | history dtype | history MB | MB read / generation | read GB/s | floor ms |")
    print("|---|---|---|---|---|---|")
    for env_id, name, nbytes, whole, gbs in floors:
        floor_ms = 1e3 * nbytes / gbs / 1e9
        print(
            f"| {env_id} | {name} | {whole / 1e6:.0f} | {nbytes / 1e6:.0f} | {gbs:.1f} | "
            f"{floor_ms:.1f} |"
        )


def bench_workers(args: argparse.Namespace) -> None:
    """One CMA-ES generation (the thesis settings, belief tracking on) in this process alone
    against split over ``--workers`` processes (:mod:`bayes_policy_search.parallel`), the
    same thetas, start states and noise, interleaved."""
    from bayes_policy_search import kernels
    from bayes_policy_search.parallel import RolloutWorkers

    kernels.warm_up()
    pool = RolloutWorkers(args.workers)
    print(
        f"| env | C x P x H | 1 process ms / generation | {args.workers} processes ms / "
        "generation | speed-up | max fitness diff |"
    )
    print("|---|---|---|---|---|---|")
    try:
        for env_id in args.envs:
            agent, gen, thetas, s0 = fitted_population(env_id)
            cfg = agent.config
            C, P, H = cfg.cmaes.popsize, cfg.particles, cfg.horizon
            engine = agent.world.rollout_engine(agent.policy, H, agent.device)
            noise = engine.draw_noise(P, gen)
            shared = pool.share(engine)
            variants = {"one": engine, "shared": shared}
            times: dict[str, list[float]] = {k: [] for k in variants}
            for e in variants.values():
                e.evaluate(thetas, s0, noise)  # warm-up (the workers' numba too)
            for _ in range(args.repeats):
                for k, e in variants.items():
                    t0 = time.perf_counter()
                    e.evaluate(thetas, s0, noise)
                    times[k].append(time.perf_counter() - t0)
            diff = float(
                (
                    engine.evaluate(thetas, s0, noise).returns
                    - shared.evaluate(thetas, s0, noise).returns
                )
                .abs()
                .max()
            )
            one, two = (1e3 * statistics.median(times[k]) for k in ("one", "shared"))
            print(
                f"| {env_id} | {C} x {P} x {H} | {one:.1f} | {two:.1f} | {one / two:.2f}x | "
                f"{diff:.1e} |"
            )
    finally:
        pool.close()


def _searches_times(engine, shared, make_jobs, repeats: int) -> tuple[dict, bool]:
    """Median seconds of one epoch's searches (``make_jobs()``) in one process, with each
    generation split over the workers, and side by side; and whether side by side gives the
    one-process final means bit for bit."""
    from bayes_policy_search.search import run_search

    variants = {
        "one": lambda: [run_search(engine, j) for j in make_jobs()],
        "split": lambda: [run_search(shared, j) for j in make_jobs()],
        "side": lambda: shared.map(run_search, make_jobs()),
    }
    times: dict[str, list[float]] = {k: [] for k in variants}
    means: dict[str, list] = {}
    for _ in range(repeats):  # interleaved, so that a slow spell of the machine hits all
        for k, run in variants.items():
            t0 = time.perf_counter()
            out = run()
            times[k].append(time.perf_counter() - t0)
            means[k] = [o.result.theta for o in out]
    same = all(np.array_equal(a, b) for a, b in zip(means["one"], means["side"], strict=True))
    return {k: statistics.median(t) for k, t in times.items()}, same


def bench_searches(args: argparse.Namespace) -> None:
    """One epoch's CMA-ES searches (Pendulum: the warm start and one restart, belief tracking
    on), from the same jobs (:func:`bayes_policy_search.search.search_jobs`): in this process
    alone, each generation split over ``--workers`` processes, and the searches side by side,
    one per process (``SharedEngine.map``, the agent's path with restarts), interleaved; at
    the thesis's 30 particles x 60 generations and at Pendulum's 10 x 180 (the same
    particle-steps).
    "same result": the side-by-side searches' final means equal the one-process ones."""
    import dataclasses
    import functools

    from bayes_policy_search import kernels
    from bayes_policy_search.optim.cmaes import CMAESTrainer
    from bayes_policy_search.parallel import RolloutWorkers
    from bayes_policy_search.search import PolicySearch, search_jobs

    def make_jobs(cfg, agent, engine):
        sampler = agent.world.start_sampler()
        search = PolicySearch(
            cfg, CMAESTrainer(cfg.cmaes, 0), torch.Generator().manual_seed(0), sampler,
            agent.search.episode_steps,
        )  # fmt: skip
        return search_jobs(search, agent.policy.get_flat(), sampler, engine)

    kernels.warm_up()
    pool = RolloutWorkers(args.workers)
    print(
        f"| env | searches x C x P x H x generations | 1 process s | generations split over "
        f"{args.workers} s | searches side by side s | speed-up split | speed-up side by side "
        "| same result |"
    )
    print("|---|---|---|---|---|---|---|---|")
    try:
        for env_id in args.envs:
            agent, *_ = fitted_population(env_id)
            engine, _ = agent.world.search_engines(agent.policy, agent.device)
            shared = pool.share(engine)
            base = agent.config
            for particles, generations in ((30, 60), (10, 180)):
                cmaes = dataclasses.replace(base.cmaes, generations=generations)
                cfg = dataclasses.replace(base, particles=particles, cmaes=cmaes)
                jobs = functools.partial(make_jobs, cfg, agent, engine)
                t, same = _searches_times(engine, shared, jobs, args.repeats)
                print(
                    f"| {env_id} | {len(jobs())} x {cmaes.popsize} x {particles} x "
                    f"{engine.horizon} x {generations} | {t['one']:.1f} | {t['split']:.1f} | "
                    f"{t['side']:.1f} | {t['one'] / t['split']:.2f}x | "
                    f"{t['one'] / t['side']:.2f}x | {'yes' if same else 'no'} |"
                )
    finally:
        pool.close()


def _peak_rss_of_one_generation(env_id: str, dtype: str, tracking: bool) -> tuple[float, float]:
    """In this (fresh) process: (peak RSS growth in MB over one generation, belief-state MB)."""
    import resource

    from agents.bps import BayesPolicySearchAgent
    from bayes_policy_search import kernels, thesis_config

    kernels.warm_up()  # numba's compiler memory is not the rollout's
    cfg = thesis_config(
        env_id, episodes=1, eval_episodes=0, belief_tracking=tracking, rollout_dtype=dtype
    )
    agent = BayesPolicySearchAgent(env_id, cfg, seed=0).learn()
    agent.world.fit()
    eng = agent.world.rollout_engine(agent.policy, agent.config.horizon, agent.device)
    gen = torch.Generator().manual_seed(1)
    C, P, H = cfg.cmaes.popsize, cfg.particles, cfg.horizon
    th = torch.randn(C, agent.policy.num_params, generator=gen, dtype=torch.float64)
    s0 = agent.world.sample_start_states(P, agent.rollout_generator)
    nz = eng.draw_noise(P, gen)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KiB on Linux
    eng.evaluate(th, s0, nz)
    after = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    models = agent.world.models()
    width = sum(m.num_groups * m.feature_dim for m in models)
    itemsize = torch.tensor([], dtype=getattr(torch, dtype)).element_size()
    state = C * P * H * width * itemsize if tracking else 0
    return (after - before) / 1024, state / 1e6


def bench_memory(args: argparse.Namespace) -> None:
    """Peak memory of one generation, each measured in a fresh process (peak RSS growth)."""
    import subprocess

    print(
        "| env | C x P x H | tracking | rollout dtype | peak RSS growth MB | belief history MB "
        "(C P H sum G D x itemsize) |"
    )
    print("|---|---|---|---|---|---|")
    from bayes_policy_search import thesis_config

    for env_id in args.envs:
        cfg = thesis_config(env_id)
        shape = f"{cfg.cmaes.popsize} x {cfg.particles} x {cfg.horizon}"
        for tracking in (True, False):
            for dtype in ("float64", "float32"):
                code = (
                    "import sys, torch; torch.set_num_threads(1); "
                    f"sys.path.insert(0, {str(Path(__file__).resolve().parents[1])!r}); "
                    f"sys.path.insert(0, {str(Path(__file__).resolve().parent)!r}); "
                    "import bench; "
                    f"print(*bench._peak_rss_of_one_generation({env_id!r}, {dtype!r}, {tracking}))"
                )
                out = subprocess.run(
                    [sys.executable, "-c", code], capture_output=True, text=True, check=True
                ).stdout.split()
                peak, state = float(out[-2]), float(out[-1])
                print(
                    f"| {env_id} | {shape} | {'on' if tracking else 'off'} | {dtype} | "
                    f"{peak:.0f} | {state:.0f} |"
                )


def bench_scaling(args: argparse.Namespace) -> None:
    """Time per generation (tracking on) as C x P, H and D grow, one axis at a time around the
    Pendulum thesis config; fits the log-log slope of each axis; writes docs/scaling.png."""
    from agents.bps import BayesPolicySearchAgent
    from bayes_policy_search import thesis_config

    base = {"particles": 30, "horizon": 35, "features": 50}
    axes = {
        "particles": [8, 30, 120, 480],  # C = 16, so C x P = 128 .. 7680
        "horizon": [10, 35, 70, 140],
        "features": [32, 64, 128, 256, 512],
    }
    results: dict[str, list[tuple[int, float]]] = {}
    print("| axis | value | C x P | H | D (dynamics and reward) | ms / generation |")
    print("|---|---|---|---|---|---|")
    for axis, values in axes.items():
        results[axis] = []
        for v in values:
            cfg = {**base, axis: v}
            config = thesis_config(
                "Pendulum-v1",
                episodes=1,
                eval_episodes=0,
                fit_iterations=5,
                particles=cfg["particles"],
                horizon=cfg["horizon"],
                features=cfg["features"],
                reward_features=cfg["features"],
            )
            agent = BayesPolicySearchAgent("Pendulum-v1", config, seed=0).learn()
            agent.world.fit()
            eng = agent.world.rollout_engine(agent.policy, agent.config.horizon, agent.device)
            gen = torch.Generator().manual_seed(1)
            C = config.cmaes.popsize
            th = torch.randn(C, agent.policy.num_params, generator=gen, dtype=torch.float64)
            s0 = agent.world.sample_start_states(config.particles, agent.rollout_generator)
            nz = eng.draw_noise(config.particles, gen)
            ms = 1e3 * median_time(
                lambda e=eng, t=th, s=s0, n=nz: e.evaluate(t, s, n), args.repeats, 1
            )
            results[axis].append((v, ms))
            print(
                f"| {axis} | {v} | {C * cfg['particles']} | {cfg['horizon']} | "
                f"{cfg['features']} | {ms:.0f} |",
                flush=True,
            )
    print("\n| axis | fitted exponent (log-log slope) |\n|---|---|")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    fig, axs = plt.subplots(1, 3, figsize=(11, 3.4))
    labels = {"particles": "C x P (C = 16)", "horizon": "H", "features": "D"}
    for ax, (axis, pts) in zip(axs, results.items()):
        x = np.array([p[0] * (16 if axis == "particles" else 1) for p in pts], dtype=float)
        y = np.array([p[1] for p in pts])
        slope = np.polyfit(np.log(x), np.log(y), 1)[0]
        print(f"| {labels[axis]} | {slope:.2f} |")
        ax.loglog(x, y, "o-")
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.set_xlabel(labels[axis])
        ax.set_title(f"slope {slope:.2f}", fontsize=10)
    axs[0].set_ylabel("ms per generation")
    fig.suptitle("Pendulum config, tracking on, float64, 1 thread", fontsize=10)
    fig.tight_layout()
    out = Path(__file__).resolve().parents[1] / "docs" / "scaling.png"
    fig.savefig(out, dpi=90)
    print(f"\nwrote {out}")


def bench_breakdown(args: argparse.Namespace) -> None:
    """Where a Pendulum generation (tracking on) spends its time, by wrapping engine methods."""
    import collections

    from agents.bps import BayesPolicySearchAgent
    from bayes_policy_search import belief, belief_embedding, kernels, thesis_config

    cfg = thesis_config("Pendulum-v1", episodes=1, eval_episodes=0)
    agent = BayesPolicySearchAgent("Pendulum-v1", cfg, seed=0).learn()
    agent.world.fit()
    eng = agent.world.rollout_engine(agent.policy, agent.config.horizon, agent.device)
    gen = torch.Generator().manual_seed(1)
    th = torch.randn(cfg.cmaes.popsize, agent.policy.num_params, generator=gen, dtype=torch.float64)
    s0 = agent.world.sample_start_states(cfg.particles, agent.rollout_generator)
    nz = eng.draw_noise(cfg.particles, gen)
    acc: dict[str, float] = collections.defaultdict(float)

    def wrap(owner, name, key):
        f = getattr(owner, name)

        def timed(*a, **k):
            t0 = time.perf_counter()
            out = f(*a, **k)
            acc[key] += time.perf_counter() - t0
            return out

        setattr(owner, name, timed)

    wrap(belief.TrackedPosterior, "predict", "TrackedPosterior.predict (history products)")
    wrap(belief.TrackedPosterior, "observe", "TrackedPosterior.observe (history row, probes)")
    wrap(belief.TrackedPosterior, "features", "TrackedPosterior.features (cos, whitening, mean)")
    wrap(type(agent.policy), "population_forward", "policy population forward")
    wrap(belief_embedding.BeliefEmbedding, "__call__", "belief embedding")
    kernels.warm_up()
    for kernel in ("fused", "torch"):
        eng.kernel = kernel
        for _ in range(2):
            eng.evaluate(th, s0, nz)
        acc.clear()
        total = 0.0
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            eng.evaluate(th, s0, nz)
            total += time.perf_counter() - t0
        print(
            f"\nhistory kernel {kernel}: {1e3 * total / args.repeats:.0f} ms per generation "
            f"(mean of {args.repeats})"
        )
        nz1 = eng.draw_noise(1, gen)
        one = 1e3 * median_time(lambda nz1=nz1: eng.evaluate(th[:1], s0[:1], nz1), args.repeats)
        print(f"the same rollout with C x P = 1 x 1 (per-op cost only): {one:.0f} ms")
        print("| part | ms / generation | share |\n|---|---|---|")
        parts = sorted(acc.items(), key=lambda kv: -kv[1])
        acc.clear()
        for k, v in parts:
            print(f"| {k} | {1e3 * v / args.repeats:.0f} | {100 * v / total:.0f}% |")


@contextlib.contextmanager
def c_stdout_to_stderr():
    """PyBullet's C code prints (``argv[0]=``) to file descriptor 1, into the table on stdout;
    this sends descriptor 1 to stderr meanwhile."""
    sys.stdout.flush()
    saved = os.dup(1)
    os.dup2(2, 1)
    try:
        yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)


def bench_reward(args: argparse.Namespace) -> None:
    """What the learned reward costs against the task's known one in one CMA-ES generation of
    the fitness (belief tracking on: with the learned reward every particle also tracks the
    reward model's posterior), for each env of ``--envs`` at its thesis settings, on models
    fitted to the first random episode (the same seed, so the same episode, for both); the two
    are timed in turn, so that a slow spell of the machine hits both. The models' fit is not
    timed here: a refit warm-starts from the last hyperparameters, so repeated fits time
    nothing a run does. Every particle runs to the horizon (``skip_ended`` off): the two
    agents' dynamics fits differ (the reward model draws from the same generator), so where
    their imagined episodes end differs, and with the skip on that, not the reward model,
    decides the ratio on the PyBullet tasks (learned faster than known); ``ended`` times the
    skip."""
    from agents.bps import BayesPolicySearchAgent
    from bayes_policy_search import kernels, thesis_config

    kernels.warm_up()
    print("| env | C x P x H | reward | reward features | generation ms | ratio to known |")
    print("|---|---|---|---|---|---|")
    for env_id in args.envs:
        runs, configs = {}, {}
        for reward in ("known", "learned"):
            overrides: dict = {"episodes": 1, "eval_episodes": 0, "reward": reward}
            if reward == "known" and thesis_config(env_id).terminal_reward_scale is not None:
                overrides["terminal_reward_scale"] = None  # a prior of the learned reward only
            cfg = configs[reward] = thesis_config(env_id, **overrides)
            with c_stdout_to_stderr():
                agent = BayesPolicySearchAgent(env_id, cfg, seed=0).learn()
            agent.world.fit()
            eng = agent.world.rollout_engine(agent.policy, cfg.horizon, agent.device)
            eng.skip_ended = False
            gen = torch.Generator().manual_seed(1)
            n = agent.policy.num_params
            th = torch.randn(cfg.cmaes.popsize, n, generator=gen, dtype=torch.float64)
            s0 = agent.world.sample_start_states(cfg.particles, agent.rollout_generator)
            runs[reward] = functools.partial(eng.evaluate, th, s0, eng.draw_noise(len(s0), gen))
        times: dict[str, list[float]] = {reward: [] for reward in runs}
        for i in range(2 + args.repeats):  # two warm-up rounds, then interleaved
            for reward, run in runs.items():
                t0 = time.perf_counter()
                run()
                if i >= 2:
                    times[reward].append(time.perf_counter() - t0)
        known_ms = 1e3 * statistics.median(times["known"])
        for reward, cfg in configs.items():
            ms = 1e3 * statistics.median(times[reward])
            features = cfg.reward_features if reward == "learned" else "-"
            shape = f"{cfg.cmaes.popsize} x {cfg.particles} x {cfg.horizon}"
            print(
                f"| {env_id} | {shape} | {reward} | {features} | {ms:.1f} | {ms / known_ms:.2f}x |"
            )


def bench_ended(args: argparse.Namespace) -> None:
    """One CMA-ES generation (thesis settings, belief tracking on) on a task whose imagined
    episodes end (the PyBullet pendulums' termination and rail ends), with the engine skipping
    ended particles (``RolloutEngine.skip_ended``: no history products for them, and no steps
    once all have ended) against computing every particle to the horizon (the engine before
    it), the same thetas, start states and noise, interleaved; the fitness is bit for bit the
    same (its largest difference is printed). Models fitted on
    the first random episode and a population of random weights: the regime of the first
    searches, whose candidates fall soonest. Printed beside it: the share of particle-steps
    after the particle ended, and the history rows the fused kernel read against those it
    reads for every particle."""
    from unittest import mock

    from bayes_policy_search import kernels

    kernels.warm_up()
    step = kernels.history_step
    calls: list[tuple[int, int, int]] = []  # per kernel call: t, groups, running particles

    def counting(hist, dinv2, zeta, t, psi, *rest):
        active, batch = rest[-1], rest[-2]
        calls.append((t, hist.shape[0] // batch, int(active.sum()) if len(active) else batch))
        return step(hist, dinv2, zeta, t, psi, *rest)

    print(
        "| env | C x P x H | particle-steps ended | history rows read | every particle ms "
        "| skipping ended ms | ratio | max fitness diff |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for env_id in args.envs:
        with c_stdout_to_stderr():
            agent, gen, thetas, s0 = fitted_population(env_id)
        cfg = agent.config
        C, P, H = cfg.cmaes.popsize, cfg.particles, cfg.horizon
        eng = agent.world.rollout_engine(agent.policy, H, agent.device)
        eng.kernel = "fused"
        if eng.terminal_fn is None and eng.boundary_fn is None:
            raise SystemExit(f"{env_id}: its imagined episodes never end; nothing to skip")
        noise = eng.draw_noise(P, gen)
        times: dict[bool, list[float]] = {False: [], True: []}
        out = {}
        for i in range(2 + args.repeats):  # two warm-up rounds, then interleaved
            for skip in times:
                eng.skip_ended = skip
                t0 = time.perf_counter()
                out[skip] = eng.evaluate(thetas, s0, noise)
                if i >= 2:
                    times[skip].append(time.perf_counter() - t0)
        read = {}
        with mock.patch.object(kernels, "history_step", counting):
            for skip in (False, True):
                eng.skip_ended = skip
                calls.clear()
                eng.evaluate(thetas, s0, noise)
                read[skip] = sum(t * groups * on for t, groups, on in calls)
        models = sum(1 for t, _, _ in calls if t == 0)  # tracked models, one call each a step
        B = C * P
        ended = 1.0 - sum(on for _, _, on in calls) / models / (H * B)
        ms = {k: 1e3 * statistics.median(v) for k, v in times.items()}
        diff = (out[False].returns - out[True].returns).abs().max().item()
        print(
            f"| {env_id} | {C} x {P} x {H} | {100 * ended:.0f}% | "
            f"{100 * read[True] / read[False]:.0f}% | {ms[False]:.1f} | {ms[True]:.1f} | "
            f"{ms[False] / ms[True]:.2f}x | {diff:.1e} |"
        )


def bench_evaluation(args: argparse.Namespace) -> None:
    """The harness's 10 evaluation episodes (after every real episode), one after another vs
    in lockstep, for an agent fitted on one random episode (its random initial policy)."""
    import gymnasium

    from agents.bps import BayesPolicySearchAgent
    from bayes_policy_search import thesis_config
    from bayes_policy_search.evaluation import evaluate

    print("| env | episodes x steps | one after another s | lockstep s | ratio | max return diff |")
    print("|---|---|---|---|---|---|")
    for env_id in args.envs:
        cfg = thesis_config(env_id, episodes=1, eval_episodes=0)
        agent = BayesPolicySearchAgent(env_id, cfg, seed=0).learn()
        agent.world.fit()
        n = thesis_config(env_id).eval_episodes
        envs = [gymnasium.make(env_id) for _ in range(n)]
        seq_t, lock_t = [], []
        for _ in range(args.repeats):  # interleaved
            t0 = time.perf_counter()
            seq = evaluate(agent, agent.env, episodes=n)
            seq_t.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            lock = evaluate(agent, agent.env, episodes=n, envs=envs)
            lock_t.append(time.perf_counter() - t0)
        steps = agent.env.spec.max_episode_steps
        diff = max(abs(a - b) for a, b in zip(seq.returns, lock.returns))
        a, b = statistics.median(seq_t), statistics.median(lock_t)
        print(f"| {env_id} | {n} x {steps} | {a:.2f} | {b:.2f} | {a / b:.1f}x | {diff:.1e} |")


def bench_pilco(args: argparse.Namespace) -> None:
    """PILCO's cost against its data size N (the GP conditions on at most ``max_data``
    points): one GP fit (LML, ``gp_iterations`` L-BFGS iterations) and one evaluation of the
    policy objective with its gradient (the moment-matched rollout of the Pendulum default:
    B start Gaussians, H steps, M basis functions), on N transitions of random-action
    Pendulum episodes. An epoch needs one fit and at least ``policy_iterations`` objective
    evaluations (L-BFGS takes one or more per iteration), so the last column is a lower
    bound on the time of one epoch's model and policy search."""
    import gymnasium

    from agents.pilco import PILCOAgent, pilco_config
    from agents.pilco_gp import SEGaussianProcess

    env_id = "Pendulum-v1"
    sizes = [50, 100, 150, 300]
    env = gymnasium.make(env_id)
    rng = np.random.default_rng(0)
    X, Y = [], []
    obs, _ = env.reset(seed=0)
    while len(X) < max(sizes):
        a = rng.uniform(-2.0, 2.0, size=1)
        nxt, _, term, trunc, _ = env.step(a)
        X.append(np.concatenate([obs, a]))
        Y.append(nxt - obs)
        obs = nxt if not (term or trunc) else env.reset(seed=int(rng.integers(1 << 30)))[0]
    X_all = torch.tensor(np.array(X), dtype=torch.float64)
    Y_all = torch.tensor(np.array(Y), dtype=torch.float64)
    c = pilco_config(env_id)
    print(
        f"Pendulum-v1 default: B = {c.start_components} start Gaussians, H = {c.horizon}, "
        f"M = {c.basis_functions}, {c.gp_iterations} GP and {c.policy_iterations} policy "
        f"L-BFGS iterations; the default max_data is {c.max_data}."
    )
    print("")
    print("| N | GP fit s | objective + gradient ms | epoch lower bound s |")
    print("|---|---|---|---|")
    for n in sizes:
        agent = PILCOAgent(env_id, pilco_config(env_id, max_data=n), seed=0)
        t0 = time.perf_counter()
        agent.model = SEGaussianProcess.fit(
            X_all[:n], Y_all[:n], iterations=c.gp_iterations, max_points=n
        )
        fit_s = time.perf_counter() - t0
        m0, S0 = agent.start_distribution()
        params = list(agent.controller.parameters())

        def objective_and_gradient(agent=agent, m0=m0, S0=S0, params=params) -> None:
            for p in params:
                p.grad = None
            costs, _, _ = agent.rollout(m0, S0)
            costs.sum(0).mean().backward()

        t_obj = median_time(objective_and_gradient, repeats=max(1, args.repeats // 2), warmup=1)
        epoch = fit_s + c.policy_iterations * t_obj
        print(f"| {n} | {fit_s:.1f} | {1e3 * t_obj:.0f} | {epoch:.0f} |")


# BENCHMARKS.md: one section per output file in results/bench/, in this order, each with the
# command that writes it (``bench.py report`` assembles them; nothing in it is typed by hand)
SECTIONS = [
    ("blr", "Bayesian linear regression: fit, rank-one update against refactorisation", "blr"),
    (
        "generation_1thread",
        "One CMA-ES generation against the seed code's per-particle loop, 1 thread",
        "generation --threads 1",
    ),
    ("generation_2threads", "One CMA-ES generation, 2 threads", "generation --threads 2"),
    (
        "generation_1thread_busy",
        "One CMA-ES generation, 1 thread, a busy neighbour (a one-thread training run)",
        "generation --threads 1",
    ),
    (
        "generation_2threads_busy",
        "One CMA-ES generation, 2 threads, a busy neighbour (a one-thread training run)",
        "generation --threads 2",
    ),
    ("breakdown", "Where a generation spends its time", "breakdown --threads 1"),
    (
        "reward",
        "The learned reward against the known one: one generation",
        "reward --threads 1 --envs Pendulum-v1 MountainCarContinuous-v0 "
        "InvertedPendulumBulletEnv-v0",
    ),
    ("memory", "Peak memory of one generation", "memory"),
    (
        "evaluation",
        "Evaluation episodes, lockstep against one after another",
        "evaluation --threads 1",
    ),
    ("scaling", "Time against C x P, H and D (docs/scaling.png)", "scaling --threads 1"),
    ("workers", "One generation split over two processes", "workers --threads 1"),
    (
        "searches",
        "An epoch's two searches side by side in two processes",
        "searches --threads 1 --repeats 3 --envs Pendulum-v1",
    ),
    ("pilco", "PILCO: GP fit and policy objective against the data size", "pilco --threads 1"),
    (
        "ended",
        "Ended imagined particles skipped (RolloutEngine.skip_ended), a first search",
        "ended --threads 1 --envs InvertedPendulumBulletEnv-v0 InvertedDoublePendulumBulletEnv-v0",
    ),
    ("quickstart", "The README's quickstart, wall time", "quickstart --repeats 3"),
    (
        "quickstart_generations",
        "The quickstart against the thesis's search (30 particles for 60 CMA-ES generations, "
        "no margin in the incumbent check)",
        "quickstart --repeats 2 --variant '--particles 30 --cmaes.generations 60 "
        "--incumbent-margin 0'",
    ),
]


def bench_quickstart(args: argparse.Namespace) -> None:
    """The README's quickstart (``scripts/train.py --env Pendulum-v1``, its default workers,
    ``--threads`` as given here, console progress off) as the user runs it, in a fresh
    process each time: wall seconds from launch to exit, the checkpoint reload and its
    evaluation included. Beside it the same run with continued particles off, interleaved, to
    show what they cost. "final eval": the reloaded agent's evaluation mean return, one per
    repeat (seed 0 each time). ``--variant FLAGS`` (repeatable) times those train.py flags in
    place of continued particles off."""
    import json
    import shlex
    import subprocess
    import tempfile

    if args.envs != DEFAULT_ENVS:
        raise SystemExit("bench.py quickstart: drop --envs; the quickstart is Pendulum-v1's")
    train = Path(__file__).resolve().parent / "train.py"
    extra = args.variant or ["--continued-starts 0"]
    variants = [("today's defaults", []), *((flags, shlex.split(flags)) for flags in extra)]
    times: dict[str, list[float]] = {name: [] for name, _ in variants}
    finals: dict[str, list[float]] = {name: [] for name, _ in variants}
    for _ in range(args.repeats):  # interleaved, so that a slow spell of the machine hits both
        for name, flags in variants:
            with tempfile.TemporaryDirectory() as logdir:
                cmd = [sys.executable, str(train), "--env", "Pendulum-v1", "--quiet"]
                cmd += ["--threads", str(args.threads)]  # train.py's default, 1, unless given
                t0 = time.perf_counter()
                subprocess.run([*cmd, "--logdir", logdir, *flags], check=True)
                times[name].append(time.perf_counter() - t0)
                (run,) = Path(logdir).iterdir()
                summary = json.loads((run / "summary.json").read_text())
                finals[name].append(summary["reloaded_eval_mean_return"])
    base = statistics.median(times[variants[0][0]])
    print("| run | repeats | median wall s | min s | max s | ratio to defaults | final eval |")
    print("|---|---|---|---|---|---|---|")
    for name, _ in variants:
        t = times[name]
        med = statistics.median(t)
        evals = ", ".join(f"{v:.0f}" for v in finals[name])
        print(
            f"| {name} | {len(t)} | {med:.1f} | {min(t):.1f} | {max(t):.1f} | "
            f"{med / base:.2f}x | {evals} |"
        )


def write_report(bench_dir: Path, out: Path) -> None:
    """BENCHMARKS.md from the tables in ``bench_dir`` (the machine and date from each file's
    first line)."""
    lines = [
        "# Benchmarks",
        "",
        "Generated by `scripts/bench.py report` from `results/bench/*.md`; each table is the "
        "output of the command above it, medians of repeated runs after warm-up, one run per "
        "table (compare numbers within a table only). Machine: the project's 2-core x86_64 VM "
        f"(24 GiB), {platform.python_implementation()} {platform.python_version()}; its CPU "
        "kind changes between sessions, and each table's first line names the CPU it ran on "
        "(tables measured before that line named it say only x86_64). No GPU was "
        "available to this project, so there are no CUDA timings.",
        "",
    ]
    for name, title, command in SECTIONS:
        path = bench_dir / f"{name}.md"
        if not path.is_file():
            continue
        body = path.read_text().strip().splitlines()
        lines += [f"## {title}", "", "```bash",
                  f".venv/bin/python scripts/bench.py {command} > results/bench/{name}.md", "```",
                  "", f"Measured: {body[0].lstrip('# ')}", "", *body[1:], ""]  # fmt: skip
    out.write_text("\n".join(lines))


def main() -> int:
    if sys.argv[1:2] == ["report"]:
        root = Path(__file__).resolve().parents[1]
        write_report(root / "results" / "bench", root / "BENCHMARKS.md")
        return 0
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument(
        "what",
        choices=[
            "blr",
            "generation",
            "scaling",
            "breakdown",
            "reward",
            "memory",
            "evaluation",
            "pilco",
            "workers",
            "searches",
            "quickstart",
            "ended",
        ],
    )
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument("--envs", nargs="+", default=DEFAULT_ENVS)
    p.add_argument("--reference-candidates", type=int, default=2)
    p.add_argument("--workers", type=int, default=2, help="processes, for 'workers' and 'searches'")
    p.add_argument(
        "--variant",
        action="append",
        help="for 'quickstart': train.py flags timed beside the defaults, e.g. "
        "'--particles 10 --cmaes.generations 180' (repeatable; default '--continued-starts 0')",
    )
    args = p.parse_args()
    if args.variant and args.what != "quickstart":
        p.error(f"--variant applies to 'quickstart', not {args.what!r}")
    torch.set_num_threads(args.threads)
    print(
        f"# {args.what}: torch {torch.__version__}, {args.threads} thread(s), "
        f"{cpu()['model']}, {time.strftime('%Y-%m-%d')}"  # timings depend on the CPU kind
    )
    {
        "blr": bench_blr,
        "generation": bench_generation,
        "scaling": bench_scaling,
        "breakdown": bench_breakdown,
        "reward": bench_reward,
        "memory": bench_memory,
        "evaluation": bench_evaluation,
        "pilco": bench_pilco,
        "workers": bench_workers,
        "searches": bench_searches,
        "quickstart": bench_quickstart,
        "ended": bench_ended,
    }[args.what](args)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
