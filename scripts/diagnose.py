"""What separates imagined from real returns? Diagnose a saved agent on evaluation starts.

    python scripts/diagnose.py runs/Pendulum-v1__bps__1__.../agent.pt --episodes 10

For each evaluation seed it reports the real return of the whole episode, the real return of
its first H steps, and the imagined returns (mean over particles) from the same start state of
the same policy under the fitted models (without ``reward_optimism``'s bonus: the models' own
prediction), over H steps and over the whole episode length. If
the imagined whole-episode return is as bad as the real one, the policy is short-sighted (it
was optimised over H steps only); if it is good while the real one is bad, the model is wrong
where the policy goes; if imagined and real agree over H but the episode still fails, the
failure happens after the horizon.

    python scripts/diagnose.py EARLY/agent.pt --policy-of LATE/agent.pt

judges another agent's policy (say, one that solves the task, saved after more episodes of the
same run) by this agent's models: its real returns, its imagined whole-episode returns under
these models, and these models' one-step errors along its real episodes. If a policy that
solves the task scores badly under the early models, the early data do not support it: the
models are wrong where it goes, and no search on them can find it.

    python scripts/diagnose.py RUN/agent.pt --episode-ends 6

shows how each real episode in the checkpoint ended: its length, the largest reward it was
paid (how far towards the goal its data reach) and its last 6 transitions (observation after
the step, and the action). Where the episodes of a balance task end with the cart at the end
of its rail, the wall, not the pole's control, ended them.

    python scripts/diagnose.py RUN/agent.pt --imagined-ends --imagined-noise epistemic

shows how long the policy's real evaluation episodes last against its imagined particles from
the same start states over the episode's whole length, and whether the task's termination or
its boundary (a rail's end) ended them. Particles that end far sooner than the real episodes
judge the policy in a world harsher than the real one; ``--imagined-noise`` (any mode that
imagines) overrides the checkpoint's ``imagined_noise`` to compare.

    python scripts/diagnose.py RUN/agent.pt --held-out
    python scripts/diagnose.py RUN/agent.pt --held-out shared_covariance

refits the models on the first k real episodes, for each k, and scores each fit's one-step
predictions of episode k + 1 (RMSE in raw units, NLL in normalised units), under the
checkpoint's config and under the same with one field switched the other way:
``linear_features`` (SE against SE + linear, the default) or ``shared_covariance`` (one
multi-output dynamics model against one per output): which the checkpoint's own data favour,
held out. Per state output it also prints the calibration of each fit's epistemic variance
(mean squared error over it): below 1, the imagined particles spread faster than the real
system goes astray, a model more pessimistic than the world.

    python scripts/diagnose.py RUN/agent.pt --fitness-noise 7 14 21

scores one CMA-ES generation of candidates around the checkpoint's policy (its popsize, at
``sigma0``) under its fit, on 10 independent draws of start states and noise at each particle
count, and prints how well two draws agree on the ranking of the candidates (mean Spearman
correlation), beside the sd of the candidates' expected fitness and of the draw's noise. Near
0 the search selects by the draw, not by the policies, and more particles are what it lacks.

    python scripts/diagnose.py RUN/agent.pt --reward-at=1,0,0,0 --reward-at=-1,0,0,0

prints what the learned reward model predicts at each input (``s, a``, or ``s, a, s'`` where
the task's reward reads the next state; Pendulum: cos, sin, angular velocity, torque): its mean
and epistemic sd, beside its prior mean, where it reverts far from the data (the mean reward it
was fitted on, or zero with ``reward_prior_mean="zero"``), the largest reward it was fitted on,
and its length-scales in input units. If the goal is predicted at about the prior mean with the
prior's sd, the data have not been near it and the fit knows it; if it is predicted confidently
low, the fit carries other regions' rewards there.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from agents.bps import BayesPolicySearchAgent
from bayes_policy_search import model_checks
from bayes_policy_search.evaluation import EVAL_SEED_OFFSET, Episode, run_episode
from bayes_policy_search.tasks import episode_decisions, time_limit_of


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("checkpoint")
    p.add_argument("--episodes", type=int, help="evaluation episodes (default 10)")
    p.add_argument("--particles", type=int, help="imagined particles (default 50)")
    p.add_argument("--threads", type=int, default=1)
    mode = p.add_mutually_exclusive_group()  # one question per call: none is silently skipped
    mode.add_argument("--policy-of", metavar="CHECKPOINT", help="judge this agent's policy instead")
    mode.add_argument(
        "--episode-ends", type=int, metavar="K", help="show the last K steps of each real episode"
    )
    mode.add_argument(
        "--imagined-ends",
        action="store_true",
        help="how long the policy's imagined particles last against its real episodes",
    )
    mode.add_argument(
        "--held-out",
        nargs="?",
        const="linear_features",
        choices=HELD_OUT_SWITCHES,
        metavar="FIELD",
        help="fits on the first k episodes scored on episode k + 1, under the checkpoint's "
        "config and with FIELD switched: linear_features (default: SE against SE + linear) "
        "or shared_covariance (one multi-output dynamics model against one per output)",
    )
    mode.add_argument(
        "--fitness-noise",
        type=int,
        nargs="*",
        metavar="P",
        help="how far one generation's fitness ranks its candidates by the draw, at these "
        "particle counts (default: the checkpoint's)",
    )
    mode.add_argument(
        "--reward-at",
        action="append",
        metavar="X",
        help="the learned reward's prediction at this comma-separated input (repeatable; "
        "--reward-at=X where X starts with a minus sign)",
    )
    p.add_argument(
        "--imagined-noise",
        choices=("predictive", "epistemic"),
        help="imagine with this BPSConfig.imagined_noise instead of the checkpoint's",
    )
    args = p.parse_args()
    fixed = (args.episode_ends, args.reward_at, args.fitness_noise, args.held_out)
    if any(v is not None for v in fixed):
        for flag in ("episodes", "particles", "imagined_noise"):
            if getattr(args, flag) is not None:
                p.error(
                    f"--{flag.replace('_', '-')} has no use with --episode-ends, --reward-at, "
                    "--held-out or --fitness-noise; drop it"
                )
    args.episodes = 10 if args.episodes is None else args.episodes
    args.particles = 50 if args.particles is None else args.particles
    torch.set_num_threads(args.threads)
    agent = BayesPolicySearchAgent.load(args.checkpoint)
    if args.imagined_noise is not None:
        agent.config = agent.world.config = agent.config.replace(imagined_noise=args.imagined_noise)
    if args.episode_ends is not None:
        episode_ends(agent, args.episode_ends)
        return 0
    if args.reward_at is not None:
        reward_at(agent, [_floats(x) for x in args.reward_at])
        return 0
    if args.held_out is not None:
        held_out(agent, args.held_out)
        return 0
    if not agent.world.fitted:
        raise SystemExit(
            f"diagnose: {args.checkpoint} was saved before its models were fitted (after the "
            "random episode only); give a checkpoint saved after a policy episode"
        )
    if args.fitness_noise is not None:
        fitness_noise(agent, args.fitness_noise or [agent.config.particles])
        return 0
    if args.policy_of is not None:
        judge_other_policy(agent, BayesPolicySearchAgent.load(args.policy_of), args)
        return 0
    if args.imagined_ends:
        imagined_ends(agent, args)
        return 0
    c = agent.config
    # the policy's belief input reads the fit it was chosen under (config.incumbent_own_fit)
    inputs = agent.world.policy_models
    horizon = agent.world.horizon  # the next epoch's (BPSConfig.horizon_max)
    engine_h = agent.world.rollout_engine(
        agent.policy, horizon, agent.device, inputs, optimistic=False
    )
    print(f"{agent.task.env_id}, after {agent.num_episodes} episodes, H={horizon}, gamma={c.gamma}")
    print(
        "| eval seed | real return | real first-H (disc.) | imagined first-H (disc.) | "
        "imagined whole episode | real whole episode (disc.) |"
    )
    print("|---|---|---|---|---|---|")
    gen = torch.Generator().manual_seed(0)
    rows = []
    for seed, ep in _evaluation_episodes(agent, args.episodes):
        T = ep.steps
        disc = c.gamma ** np.arange(T)
        s0 = torch.as_tensor(ep.observations[:1]).expand(args.particles, -1)
        theta = agent.policy.get_flat().detach().unsqueeze(0)
        im_h = float(
            engine_h.evaluate(theta, s0, engine_h.draw_noise(args.particles, gen)).returns[0]
        )
        engine_t = agent.world.rollout_engine(
            agent.policy, T, agent.device, inputs, optimistic=False
        )
        im_t = float(
            engine_t.evaluate(theta, s0, engine_t.draw_noise(args.particles, gen)).returns[0]
        )
        H = min(horizon, T)
        row = (
            seed,
            ep.total_return,
            float((ep.rewards[:H] * disc[:H]).sum()),
            im_h,
            im_t,
            float((ep.rewards * disc).sum()),
        )
        rows.append(row)
        print("| " + " | ".join([str(row[0])] + [f"{v:.1f}" for v in row[1:]]) + " |")
    m = np.array([r[1:] for r in rows]).mean(0)
    print("| mean | " + " | ".join(f"{v:.1f}" for v in m) + " |")
    return 0


def _evaluation_episodes(agent: BayesPolicySearchAgent, n: int) -> Iterator[tuple[int, Episode]]:
    """``(eval seed, real episode)`` of ``agent``'s policy on the first ``n`` evaluation seeds."""
    for i in range(n):
        seed = EVAL_SEED_OFFSET + i
        yield seed, run_episode(agent.env, agent, seed=seed, max_steps=agent.config.max_decisions)


def _floats(text: str) -> list[float]:
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        values = [float("nan")]
    if not all(math.isfinite(v) for v in values):
        raise SystemExit(
            f"diagnose: --reward-at takes comma-separated finite numbers, received {text!r}"
        )
    return values


def reward_at(
    agent: BayesPolicySearchAgent, points: list[list[float]]
) -> list[tuple[float, float]]:
    """Print, and return as ``(mean, epistemic sd)``, the learned reward model's prediction at
    each input of ``points`` (see the module doc)."""
    model = agent.world.reward_model
    if model is None:
        raise SystemExit("diagnose: --reward-at needs a learned reward; this agent's is known")
    if not agent.world.fitted:
        raise SystemExit("diagnose: --reward-at needs a checkpoint saved after a model fit")
    S, A = agent.state_dim, agent.action_dim
    layout = f"s ({S}), a ({A})" + (f", s' ({S})" if model.in_dim > S + A else "")
    if any(len(x) != model.in_dim for x in points):
        bad = next(len(x) for x in points if len(x) != model.in_dim)
        raise SystemExit(
            f"diagnose: --reward-at takes {model.in_dim} numbers, {layout}; received {bad}"
        )
    x = torch.tensor(points, dtype=torch.float64)
    with torch.no_grad():
        mean, var = model.predict(x, include_noise=False)
        scales = (model.features.lengthscale.reshape(-1, model.in_dim)[0] * model.x_std).tolist()
    n = agent.world.fit_episodes
    rew = np.concatenate(agent.world.data["rew"][:n])
    print(
        f"{agent.task.env_id}: the learned reward fitted on {n} episodes ({len(rew)} steps, "
        f"largest reward {float(rew.max()):.3f}); prior mean {float(model.y_mean[0]):.3f}; "
        f"length-scales in input units ({layout}): " + " ".join(f"{v:.3g}" for v in scales)
    )
    print("| input | predicted mean | epistemic sd |")
    print("|---|---|---|")
    rows = [(float(m), float(v) ** 0.5) for m, v in zip(mean[:, 0], var[:, 0])]
    for point, (m, sd) in zip(points, rows):
        print(f"| {', '.join(f'{v:g}' for v in point)} | {m:.3f} | {sd:.3f} |")
    return rows


HELD_OUT_SWITCHES = ("linear_features", "shared_covariance")
"""--held-out: the BPSConfig fields it can switch, with how each value reads in its tables"""
_HELD_OUT_NAMES = {
    "linear_features": {False: "SE", True: "SE + linear"},
    "shared_covariance": {False: "one per output", True: "multi-output"},
}


def held_out(
    agent: BayesPolicySearchAgent, field: str = "linear_features"
) -> dict[bool, list[dict[str, float]]]:
    """Print, and return by the value of ``field``, the rows of
    ``model_checks.held_out_errors`` under the checkpoint's config and under the same with the
    boolean ``field`` (one of HELD_OUT_SWITCHES) switched: the overall one-step errors, then per
    state output its RMSE and calibration (squared error over the epistemic variance)."""
    if field not in HELD_OUT_SWITCHES:
        raise SystemExit(f"diagnose: --held-out switches one of {HELD_OUT_SWITCHES}, not {field!r}")
    if agent.num_episodes < 2:
        raise SystemExit("diagnose: --held-out needs a checkpoint with at least 2 real episodes")
    if agent.config.variance_recalibration is not None:
        raise SystemExit(
            "diagnose: --held-out refits from scratch, without the variance_recalibration "
            "scales this agent's fits were tempered by; it cannot score them as the agent fitted"
        )
    own = bool(getattr(agent.config, field))
    rows = {
        value: model_checks.held_out_errors(agent.world, **{field: value})
        for value in (own, not own)
    }
    names = _HELD_OUT_NAMES[field]
    pair = f"{names[False]}, {names[True]}"
    print(
        f"{agent.task.env_id}: the models fitted on episodes 1..k, scored on episode k + 1 "
        f"(one-step; the checkpoint's {field} is {own}: {names[own]})"
    )
    print(f"| k | fitted on | next episode | relative RMSE: {pair} | RMSE: {pair} | NLL: {pair} |")
    print("|---|---|---|---|---|---|")
    steps = [len(r) for r in agent.world.data["rew"]]
    for off, on in zip(rows[False], rows[True]):
        cells = [
            f"{off[key]:.{digits}f}, {on[key]:.{digits}f}"
            for key, digits in (
                ("relative_rmse", 3),
                ("model/dynamics_one_step_rmse", 4),
                ("model/dynamics_one_step_nll", 2),
            )
        ]
        print(
            f"| {off['k']} | {off['transitions']} | {steps[off['k']]} steps | "
            + " | ".join(cells)
            + " |"
        )
    print(
        f"\nPer state output, {pair}: RMSE (raw units) and calibration, the mean squared error "
        "over the epistemic variance (1: calibrated; below 1 the imagined steps spread more "
        "than the real errors, above 1 less)"
    )
    print("| k | output | RMSE | calibration |")
    print("|---|---:|---|---|")
    for off, on in zip(rows[False], rows[True]):
        for i in range(agent.world.state_dim):
            rmse, cal = (f"model/dynamics_{key}/{i}" for key in ("rmse", "calibration"))
            print(
                f"| {off['k']} | {i} | {off[rmse]:.4g}, {on[rmse]:.4g} "
                f"| {off[cal]:.3g}, {on[cal]:.3g} |"
            )
    return rows


FITNESS_DRAWS = 10
"""--fitness-noise: independent draws per particle count"""


def fitness_noise(agent: BayesPolicySearchAgent, particles: list[int]) -> list[dict[str, float]]:
    """Print, and return per particle count, ``model_checks.fitness_agreement`` for the
    checkpoint's fit and policy: its popsize candidates around the policy at ``sigma0``, on
    FITNESS_DRAWS draws each."""
    if any(n < 1 for n in particles):
        raise SystemExit(
            f"diagnose: --fitness-noise particle counts must be >= 1, received {particles}"
        )
    c = agent.config
    print(
        f"{agent.task.env_id}: {c.cmaes.popsize} candidates around the checkpoint's policy "
        f"(sigma {c.cmaes.sigma0}), H = {agent.world.horizon}, each on {FITNESS_DRAWS} draws of "
        "start states and noise shared by the candidates"
    )
    print(
        "| particles | rank agreement between draws | signal sd | noise sd | mean fitness "
        "| s / draw |"
    )
    print("|---|---|---|---|---|---|")
    rows = []
    for n in particles:
        gen = torch.Generator().manual_seed(0)
        t0 = time.perf_counter()
        row = model_checks.fitness_agreement(
            agent.world, agent.policy, agent.policy.get_flat().detach(),
            popsize=c.cmaes.popsize, sigma=c.cmaes.sigma0, particles=n,
            draws=FITNESS_DRAWS, generator=gen,
        )  # fmt: skip
        seconds = (time.perf_counter() - t0) / FITNESS_DRAWS
        print(
            f"| {n} | {row['rank_agreement']:.2f} | {row['signal_sd']:.1f} | "
            f"{row['noise_sd']:.1f} | {row['mean_fitness']:.1f} | {seconds:.2f} |"
        )
        rows.append(row)
    return rows


def episode_ends(agent: BayesPolicySearchAgent, k: int) -> list[tuple[int, int, np.ndarray]]:
    """Print, and return as ``(episode, steps, last (k, S + A) [s', a])``, how each real
    episode of ``agent`` ended."""
    if k < 1:
        raise SystemExit(f"diagnose: --episode-ends must be >= 1, received {k}")
    data, rows = agent.world.data, []
    print(f"{agent.task.env_id}: the last {k} steps of each of {agent.num_episodes} real episodes")
    for i, (nxt, act, rew) in enumerate(zip(data["next"], data["act"], data["rew"]), start=1):
        last = np.concatenate([nxt[-k:], act[-k:]], -1)
        kind = "random" if i <= agent.config.random_episodes else "policy"
        print(
            f"episode {i} ({kind}), {len(nxt)} steps, largest reward {float(np.max(rew)):.2f}; "
            "rows: s' then a"
        )
        for j, row in enumerate(last, start=len(nxt) - len(last)):
            print(f"  step {j}: " + " ".join(f"{v:+.3f}" for v in row))
        rows.append((i, len(nxt), last))
    return rows


def imagined_ends(
    agent: BayesPolicySearchAgent, args: argparse.Namespace
) -> list[tuple[int, int, float, float, float, dict[str, int]]]:
    """Print, and return as ``(eval seed, real steps, imagined steps 25th / 50th / 75th
    percentile, particles by what ended them)``, how long the policy lasts in its real
    evaluation episodes and its imagined particles from the same start states over the whole
    episode's decisions, under this agent's models (``model_checks.imagined_ends``)."""
    c = agent.config
    T = episode_decisions(c, time_limit_of(agent.env)) or c.incumbent_horizon or agent.world.horizon
    engine = agent.world.rollout_engine(
        agent.policy, T, agent.device, agent.world.policy_models, optimistic=False
    )
    print(
        f"{agent.task.env_id}, after {agent.num_episodes} episodes, imagined_noise="
        f"{c.imagined_noise}, {args.particles} particles over {T} steps"
    )
    print("| eval seed | real steps | imagined steps (25th, 50th, 75th pct) | ended by |")
    print("|---|---|---|---|")
    gen = torch.Generator().manual_seed(0)
    theta = agent.policy.get_flat().detach().unsqueeze(0)
    rows = []
    for seed, ep in _evaluation_episodes(agent, args.episodes):
        s0 = torch.as_tensor(ep.observations[:1]).expand(args.particles, -1)
        res = engine.evaluate(theta, s0, engine.draw_noise(args.particles, gen), record=True)
        lasted, cause = model_checks.imagined_ends(agent.world, res.states[0], res.actions[0])
        q = [float(v) for v in np.percentile(lasted, [25, 50, 75])]
        counts = {k: int((cause == k).sum()) for k in ("termination", "boundary", "none")}
        rows.append((seed, ep.steps, *q, counts))
        ended = ", ".join(f"{k} {n}" for k, n in counts.items() if n)
        print(f"| {seed} | {ep.steps} | {q[0]:.0f}, {q[1]:.0f}, {q[2]:.0f} | {ended} |")
    return rows


def judge_other_policy(
    agent: BayesPolicySearchAgent, other: BayesPolicySearchAgent, args: argparse.Namespace
) -> list[tuple[float, ...]]:
    """``other``'s policy judged by ``agent``'s models (see the module doc); prints the table
    and returns its rows ``(eval seed, real return, imagined return, dynamics RMSE, max |z|,
    reward RMSE, reward mean error)``."""
    if other.task.env_id != agent.task.env_id or other.state_dim != agent.state_dim:
        raise SystemExit(
            f"diagnose: --policy-of is an agent of {other.task.env_id}, the checkpoint one of "
            f"{agent.task.env_id}; give two agents of the same task"
        )
    mine, theirs = agent.world.embedding, other.world.embedding
    same_embedding = (mine is None and theirs is None) or (
        mine is not None
        and theirs is not None
        and mine.state_dict().keys() == theirs.state_dict().keys()
        and all(torch.equal(v, theirs.state_dict()[k]) for k, v in mine.state_dict().items())
    )
    if not same_embedding:
        # the policy would read this agent's belief embedding, not the one it was trained on
        raise SystemExit(
            "diagnose: --policy-of needs two agents with the same belief embedding (the same "
            "seed and config) or both without belief input (--no-belief-input)"
        )
    print(
        f"{agent.task.env_id}: the policy of an agent after {other.num_episodes} episodes, judged "
        f"by the models of one after {agent.num_episodes}"
    )
    print(
        "| eval seed | real return | imagined whole episode (these models) | dynamics one-step "
        "RMSE | dynamics max abs z | reward one-step RMSE | reward mean error |"
    )
    print("|---|---|---|---|---|---|---|")
    gen = torch.Generator().manual_seed(0)
    theta = other.policy.get_flat().detach().unsqueeze(0)
    rows = []
    for seed, ep in _evaluation_episodes(other, args.episodes):
        engine = agent.world.rollout_engine(other.policy, ep.steps, agent.device, optimistic=False)
        s0 = torch.as_tensor(ep.observations[:1]).expand(args.particles, -1)
        noise = engine.draw_noise(args.particles, gen)
        imagined = float(engine.evaluate(theta, s0, noise).returns[0])
        x = torch.as_tensor(np.concatenate([ep.observations, ep.actions], -1))
        nxt = torch.as_tensor(ep.next_observations)
        mean, var = agent.world.dynamics.predict(x)
        z = float(((nxt - mean).abs() / var.sqrt()).max())
        dyn_rmse = float((nxt - mean).pow(2).mean().sqrt())
        if agent.world.reward_model is not None:
            r_mean, _ = agent.world.reward_model.predict(agent.world.reward_input(x, nxt))
            err = r_mean[:, 0] - torch.as_tensor(ep.rewards)
            rew_rmse, rew_bias = float(err.pow(2).mean().sqrt()), float(err.mean())
        else:  # a known reward has no error
            rew_rmse = rew_bias = 0.0
        # the imagined return is discounted by the agent's gamma; the real one is not
        row = (seed, ep.total_return, imagined, dyn_rmse, z, rew_rmse, rew_bias)
        rows.append(row)
        print(
            f"| {seed} | {row[1]:.1f} | {row[2]:.1f} | {row[3]:.3g} | {row[4]:.1f} | "
            f"{row[5]:.3g} | {row[6]:.3g} |"
        )
    m = np.array([r[1:] for r in rows]).mean(0)
    print(f"| mean | {m[0]:.1f} | {m[1]:.1f} | {m[2]:.3g} | {m[3]:.1f} | {m[4]:.3g} | {m[5]:.3g} |")
    print(f"(imagined returns discounted by gamma = {agent.config.gamma}; real ones are not)")
    return rows


if __name__ == "__main__":
    raise SystemExit(main())
