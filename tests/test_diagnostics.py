"""The model checks (bayes_policy_search.diagnostics), their runner kind and report figures."""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from agents.runner import resolve_config, run_seed
from bayes_policy_search.diagnostics import coverage, regression_study, trajectory_calibration
from bayes_policy_search.evaluation import Episode
from bayes_policy_search.experiment import ExperimentSpec
from bayes_policy_search.model_checks import imagined_ends, one_step_error
from bayes_policy_search.report import markdown_sections, write_figures

TINY = {"max_episode_steps": 30, "fit_iterations": 5}


def test_regression_study_keys_and_shapes():
    out = regression_study(
        "Pendulum-v1",
        seed=0,
        train_episodes=1,
        features=10,
        reward_features=10,
        trajectories=3,
        state_dims=[0, 2],
        config_overrides=TINY,
    )
    assert json.loads(json.dumps(out)) == out  # plain JSON
    assert out["train_points"] == 30 and out["steps"] == 30 and out["features"] == 10
    assert out["state_dim"] == 3 and out["state_dims"] == [0, 2]
    assert out["state_names"] == ["cos(theta)", "theta dot"] and out["reward"] == "learned"
    T, k, P, S = 30, 2, 3, 3
    shapes = {
        "true_next": (T, k),
        "pred_mean": (T, k),
        "pred_std": (T, k),
        "reward": (T,),
        "reward_mean": (T,),
        "reward_std": (T,),
        "real": (T + 1, k),
        "imagined": (P, T + 1, k),
    }
    assert {key: np.shape(out["arrays"][key]) for key in shapes} == shapes
    arr = {key: np.asarray(v, dtype=float) for key, v in out["arrays"].items()}
    assert np.all(arr["pred_std"] > 0) and np.all(arr["reward_std"] > 0)
    np.testing.assert_allclose(arr["imagined"][:, 0], np.broadcast_to(arr["real"][0], (P, k)))
    m = out["metrics"]
    for block, n in (("one_step", S), ("multi_step", S), ("reward", 1)):
        assert set(m[block]) == {"rmse", "coverage_1sd", "coverage_2sd", "mean_sd"}
        assert all(len(v) == n for v in m[block].values())
        c1, c2 = np.asarray(m[block]["coverage_1sd"]), np.asarray(m[block]["coverage_2sd"])
        assert np.all((0 <= c1) & (c1 <= c2) & (c2 <= 1))
    # the stored arrays give back the stored one-step RMSE (up to the 5-digit rounding)
    rmse = np.sqrt(np.mean((arr["true_next"] - arr["pred_mean"]) ** 2, 0))
    np.testing.assert_allclose(rmse, np.asarray(m["one_step"]["rmse"])[[0, 2]], rtol=1e-3)
    assert "goal_reward" not in m
    with pytest.raises(ValueError, match="state_dims"):
        regression_study("Pendulum-v1", train_episodes=1, state_dims=[3], config_overrides=TINY)


def test_coverage_equals_a_loop():
    rng = np.random.default_rng(0)
    y, mean = rng.normal(size=(50, 3)), rng.normal(size=(50, 3))
    sd = rng.uniform(0.1, 2.0, size=(50, 3))
    slow = np.zeros((2, 3))
    for j, k in enumerate((1.0, 2.0)):
        for o in range(3):
            slow[j, o] = sum(abs(y[t, o] - mean[t, o]) <= k * sd[t, o] for t in range(50)) / 50
    np.testing.assert_allclose(coverage(y, mean, sd), slow)
    assert coverage(y[:, 0], mean[:, 0], sd[:, 0]).shape == (2,)
    with pytest.raises(ValueError, match="share one shape"):
        coverage(y, mean[:, :2], sd)


def test_calibration_of_a_perfectly_specified_toy():
    """Targets drawn from the predictive itself: about 0.683 and 0.954 inside 1 and 2 sd;
    a predictive twice too narrow covers much less. The same for trajectories: the real one
    is one more draw of the process the imagined ones sample."""
    rng = np.random.default_rng(1)
    T, S = 20_000, 2
    mean = rng.normal(size=(T, S))
    sd = rng.uniform(0.5, 2.0, size=(T, S))
    y = mean + sd * rng.normal(size=(T, S))
    cov = coverage(y, mean, sd)
    np.testing.assert_allclose(cov[0], 0.6827, atol=0.012)
    np.testing.assert_allclose(cov[1], 0.9545, atol=0.006)
    assert np.all(coverage(y, mean, sd / 2)[0] < 0.45)

    T, P = 2000, 400
    mu = np.cumsum(rng.normal(size=(T + 1, S)), 0)
    scale = rng.uniform(0.5, 2.0, size=(T + 1, S))
    imagined = mu + scale * rng.normal(size=(P, T + 1, S))
    real = mu + scale * rng.normal(size=(T + 1, S))
    cal = trajectory_calibration(real, imagined)
    np.testing.assert_allclose(cal["coverage_1sd"], 0.6827, atol=0.035)
    np.testing.assert_allclose(cal["coverage_2sd"], 0.9545, atol=0.02)
    np.testing.assert_allclose(cal["mean_sd"], scale[1:].mean(0), rtol=0.02)


def _spec(**kw) -> ExperimentSpec:
    d = {"agent": "regression", "env": "MountainCarContinuous-v0", "seeds": [0], "episodes": 1}
    d.update(kw)
    return ExperimentSpec.from_dict(d, name="tiny_regression")


def test_spec_checks_of_the_regression_kind():
    spec = _spec(trajectories=3, state_dims=[1])
    assert spec.to_dict()["state_dims"] == [1]
    _, resolved = resolve_config(spec)
    assert resolved["study"] == {"trajectories": 3, "state_dims": [1]}
    for bad, message in (
        ({"threshold": 1.0}, "does not apply"),
        ({"trajectories": 1}, "trajectories must be an integer >= 2"),
        ({"state_dims": []}, "state_dims must be"),
    ):
        with pytest.raises(ValueError, match=message):
            _spec(**bad)
    with pytest.raises(ValueError, match="applies only to agent 'regression'"):
        _spec(agent="bps", trajectories=3)
    bps = _spec(agent="bps")
    assert "trajectories" not in bps.to_dict() and "state_dims" not in bps.to_dict()


def test_runner_row_and_report_figures(tmp_path):
    spec = _spec(
        trajectories=3,
        overrides={**TINY, "features": 10, "reward_features": 10},
    )
    row = run_seed(spec, 0)
    assert row["agent"] == "regression" and row["history"] == []
    assert row["regression"]["trajectories"] == 3 and row["config"]["study"]["trajectories"] == 3
    goal = row["regression"]["metrics"]["goal_reward"]
    assert goal["points"] == 36 and len(goal["slice"]["sd"]) == 91
    assert goal["true"][2] > 99  # states past the goal pay 100 (less the action cost)
    row = json.loads(json.dumps(row))
    by_name = {spec.name: [row]}
    sections = markdown_sections(by_name)
    assert "RMSE 1-step" in sections[spec.name] and "at the goal" in sections[spec.name]
    assert spec.name not in sections["summary"]
    paths = write_figures(by_name, tmp_path)
    names = sorted(p.name for p in paths)
    assert names == [
        f"fig_{spec.name}_{kind}.png"
        for kind in ("one_step", "reward", "reward_goal", "trajectories")
    ]
    assert all(p.stat().st_size > 1000 for p in paths)


def _load_diagnose_script():
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "scripts" / "diagnose.py"
    spec = importlib.util.spec_from_file_location("diagnose_script", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_diagnose_policy_of_judges_a_later_policy_by_earlier_models(tmp_path, capsys):
    import argparse

    import torch

    from agents import BayesPolicySearchAgent
    from bayes_policy_search import thesis_config
    from bayes_policy_search.evaluation import EVAL_SEED_OFFSET, evaluate, run_episode

    diagnose = _load_diagnose_script()
    small = dict(horizon=5, particles=3, features=8, reward_features=8, eval_episodes=0,
                 eval_particles=4, restarts=0, incumbent_horizon=None, belief_input=False,
                 **TINY)  # fmt: skip
    small["cmaes"] = {"generations": 2, "popsize": 4}
    early = BayesPolicySearchAgent("Pendulum-v1", thesis_config("Pendulum-v1", **small), seed=1)
    early.learn(2)
    late = BayesPolicySearchAgent("Pendulum-v1", thesis_config("Pendulum-v1", **small), seed=2)
    late.learn(3)
    args = argparse.Namespace(episodes=2, particles=5)
    rows = diagnose.judge_other_policy(early, late, args)
    assert "judged by the models of one after 2" in capsys.readouterr().out
    real = evaluate(late, late.env, episodes=2, max_steps=30)
    assert [r[0] for r in rows] == [EVAL_SEED_OFFSET, EVAL_SEED_OFFSET + 1]
    np.testing.assert_allclose([r[1] for r in rows], real.returns, rtol=1e-12)
    ep = run_episode(late.env, late, seed=EVAL_SEED_OFFSET, max_steps=30)
    ref = one_step_error(early.world, ep)  # the same one-step errors, by the world model's own
    assert rows[0][3] == pytest.approx(ref["model/dynamics_one_step_rmse"], rel=1e-12)
    assert rows[0][5] == pytest.approx(ref["model/reward_rmse"], rel=1e-12)
    assert all(np.isfinite(r).all() for r in map(np.asarray, rows))
    # the imagined return is that of the later policy under the earlier models, from the
    # episode's start state (the script's first noise draw of a generator seeded 0)
    engine = early.world.rollout_engine(late.policy, ep.steps, torch.device("cpu"))
    s0 = torch.as_tensor(ep.observations[:1]).expand(5, -1)
    noise = engine.draw_noise(5, torch.Generator().manual_seed(0))
    theta = late.policy.get_flat().unsqueeze(0)
    assert rows[0][2] == pytest.approx(float(engine.evaluate(theta, s0, noise).returns[0]))
    own = early.world.rollout_engine(early.policy, ep.steps, torch.device("cpu"))
    mine = float(own.evaluate(early.policy.get_flat().unsqueeze(0), s0, noise).returns[0])
    assert rows[0][2] != pytest.approx(mine)  # not the early agent's own policy
    other_task = BayesPolicySearchAgent(
        "MountainCarContinuous-v0", thesis_config("MountainCarContinuous-v0", **small), seed=0
    )
    with pytest.raises(SystemExit, match="give two agents of the same task"):
        diagnose.judge_other_policy(early, other_task, args)
    # a policy with belief input reads its own agent's embedding: another seed's is refused,
    # the same seed's (the same projection) is judged
    with_input = {**small, "belief_input": True}
    a1 = BayesPolicySearchAgent("Pendulum-v1", thesis_config("Pendulum-v1", **with_input), seed=1)
    a2 = BayesPolicySearchAgent("Pendulum-v1", thesis_config("Pendulum-v1", **with_input), seed=2)
    a1.learn(2)
    a2.learn(2)
    with pytest.raises(SystemExit, match="the same belief embedding"):
        diagnose.judge_other_policy(a1, a2, args)
    with pytest.raises(SystemExit, match="the same belief embedding"):
        diagnose.judge_other_policy(early, a2, args)  # one with input, one without
    a1_later = BayesPolicySearchAgent(
        "Pendulum-v1", thesis_config("Pendulum-v1", **with_input), seed=1
    ).learn(3)
    assert len(diagnose.judge_other_policy(a1, a1_later, args)) == 2


def test_diagnose_imagined_ends_runs_the_whole_episode(capsys):
    import argparse

    from agents import BayesPolicySearchAgent
    from bayes_policy_search import thesis_config
    from bayes_policy_search.evaluation import EVAL_SEED_OFFSET, run_episode

    diagnose = _load_diagnose_script()
    small = dict(horizon=5, particles=3, features=8, reward_features=8, eval_episodes=0,
                 eval_particles=4, belief_input=False, **TINY)  # fmt: skip
    small["cmaes"] = {"generations": 2, "popsize": 4}
    env_id = "MountainCarContinuous-v0"
    agent = BayesPolicySearchAgent(env_id, thesis_config(env_id, **small), seed=0).learn(2)
    rows = diagnose.imagined_ends(agent, argparse.Namespace(episodes=2, particles=6))
    out = capsys.readouterr().out
    assert "over 30 steps" in out and "imagined_noise=predictive" in out  # the episode's 30
    for i, (seed, steps, q25, q50, q75, counts) in enumerate(rows):
        assert seed == EVAL_SEED_OFFSET + i
        assert steps == run_episode(agent.env, agent, seed=seed, max_steps=30).steps
        assert 1 <= q25 <= q50 <= q75 <= 30
        assert sum(counts.values()) == 6 and counts["boundary"] == 0  # MountainCar has none


def _two_episode_config(**overrides):
    small = dict(horizon=4, particles=3, features=6, reward_features=6, eval_episodes=0,
                 restarts=0, **TINY)  # fmt: skip
    small["cmaes"] = {"generations": 1, "popsize": 4}
    from bayes_policy_search import thesis_config

    return thesis_config("Pendulum-v1", **small, **overrides)


@pytest.fixture(scope="module")
def two_episode_agent():
    """A small Pendulum agent after its random and one policy episode (read, not changed)."""
    from agents import BayesPolicySearchAgent

    return BayesPolicySearchAgent("Pendulum-v1", _two_episode_config(), seed=0).learn(2)


def test_diagnose_episode_ends_shows_the_last_steps_of_every_real_episode(
    capsys, two_episode_agent
):
    diagnose = _load_diagnose_script()
    agent = two_episode_agent
    rows = diagnose.episode_ends(agent, 3)
    out = capsys.readouterr().out
    assert "episode 1 (random)" in out and "episode 2 (policy)" in out
    data = agent.world.data
    for rew in data["rew"]:
        assert f"steps, largest reward {float(np.max(rew)):.2f};" in out
    for k, ((i, steps, last), nxt, act) in enumerate(zip(rows, data["next"], data["act"]), 1):
        assert i == k
        assert steps == len(nxt) and last.shape == (3, 4)
        np.testing.assert_array_equal(last, np.concatenate([nxt[-3:], act[-3:]], -1))
    with pytest.raises(SystemExit, match="must be >= 1"):
        diagnose.episode_ends(agent, 0)


def test_run_episode_refuses_hold_without_random_actions():
    import gymnasium

    from bayes_policy_search.evaluation import run_episode

    with pytest.raises(ValueError, match="applies to random actions only"):
        run_episode(gymnasium.make("Pendulum-v1"), None, seed=0, hold=3)


def test_diagnose_reward_at_prints_the_learned_rewards_prediction(capsys, two_episode_agent):
    import torch

    from agents import BayesPolicySearchAgent

    diagnose = _load_diagnose_script()
    agent = two_episode_agent
    model = agent.world.reward_model
    points = [[1.0, 0.0, 0.0, 0.0], [-1.0, 0.0, 0.5, 1.0]]
    rows = diagnose.reward_at(agent, points)
    out = capsys.readouterr().out
    mean, var = model.predict(torch.tensor(points, dtype=torch.float64), include_noise=False)
    np.testing.assert_allclose([r[0] for r in rows], mean[:, 0].detach(), rtol=1e-12)
    np.testing.assert_allclose([r[1] ** 2 for r in rows], var[:, 0].detach(), rtol=1e-12)
    rew = np.concatenate(agent.world.data["rew"][: agent.world.fit_episodes])
    assert f"largest reward {float(rew.max()):.3f}" in out
    assert f"prior mean {float(rew.mean()):.3f}" in out  # the fit's targets are centred
    raw = model.features.lengthscale.detach()[0] * model.x_std
    assert " ".join(f"{v:.3g}" for v in raw.tolist()) in out
    assert f"| 1, 0, 0, 0 | {rows[0][0]:.3f} | {rows[0][1]:.3f} |" in out
    with pytest.raises(SystemExit, match="takes 4 numbers, s \\(3\\), a \\(1\\); received 3"):
        diagnose.reward_at(agent, [[1.0, 0.0, 0.0]])
    for bad in ("1,x", "1,nan,0,0", "inf"):
        with pytest.raises(SystemExit, match="comma-separated finite numbers"):
            diagnose._floats(bad)
    known = BayesPolicySearchAgent("Pendulum-v1", _two_episode_config(reward="known"), seed=0)
    with pytest.raises(SystemExit, match="needs a learned reward"):
        diagnose.reward_at(known, points)


def test_diagnose_main_runs_one_mode_and_refuses_flags_it_would_ignore(
    tmp_path, monkeypatch, capsys, two_episode_agent
):
    diagnose = _load_diagnose_script()
    ckpt = tmp_path / "agent.pt"
    two_episode_agent.save(ckpt)

    def main(*argv: str) -> tuple[int | str | None, str, str]:
        monkeypatch.setattr("sys.argv", ["diagnose.py", *argv])
        try:
            code = diagnose.main()
        except SystemExit as e:
            code = e.code
        out, err = capsys.readouterr()
        return code, out, err

    code, out, err = main(str(ckpt), "--reward-at=1,0,0,0", "--reward-at=-1,0,0.5,1")
    assert code == 0 and err == ""
    assert "| 1, 0, 0, 0 |" in out and "| -1, 0, 0.5, 1 |" in out
    code, out, _ = main(str(ckpt), "--episode-ends", "2")
    assert code == 0 and "episode 2 (policy)" in out and "| 1, 0, 0, 0 |" not in out
    code, out, _ = main(str(ckpt), "--held-out", "shared_covariance")
    assert code == 0 and "calibration" in out and "multi-output" in out
    code, out, _ = main(str(ckpt), "--held-out")
    assert code == 0 and "SE + linear" in out
    refused = [
        (["--episode-ends", "1", "--reward-at=1,0,0,0"], "not allowed with argument"),
        (["--reward-at=1,0,0,0", "--policy-of", str(ckpt)], "not allowed with argument"),
        (["--episode-ends", "1", "--episodes", "3"], "--episodes has no use with"),
        (["--reward-at=1,0,0,0", "--particles", "5"], "--particles has no use with"),
        (["--fitness-noise", "4", "--particles", "5"], "--particles has no use with"),
        (["--held-out", "--episodes", "3"], "--episodes has no use with"),
        (["--held-out", "features"], "invalid choice"),
    ]
    for argv, message in refused:
        code, out, err = main(str(ckpt), *argv)
        assert code == 2 and message in err and out == "", argv
    code, _, _ = main(str(ckpt), "--reward-at=1,nan,0,0")
    assert "comma-separated finite numbers" in str(code)


@pytest.mark.parametrize(("termination", "boundary"), [(True, True), (True, False), (False, True)])
def test_imagined_ends_equals_a_step_by_step_loop(termination, boundary):
    """model_checks.imagined_ends against a loop over particles and steps: each particle lasts
    up to its first ending step, a boundary wins a tie, the functions the config turns off
    never end one."""
    g = torch.Generator().manual_seed(0)
    P, T = 40, 12
    states = torch.cumsum(0.3 * torch.randn(P, T + 1, 2, generator=g, dtype=torch.float64), 1)
    actions = torch.randn(P, T, 1, generator=g, dtype=torch.float64)
    term = lambda s, a, s2: s2[..., 1] < -0.8  # noqa: E731
    wall = lambda s, a, s2: s2[..., 0].abs() >= 1.0  # noqa: E731
    world = SimpleNamespace(
        config=SimpleNamespace(imagined_termination=termination, imagined_boundary=boundary),
        terminal_fn=term,
        boundary_fn=wall,
    )
    lasted, cause = imagined_ends(world, states, actions)
    for p in range(P):
        want, why = T, "none"
        for t in range(T):
            s, a, s2 = states[p, t], actions[p, t], states[p, t + 1]
            at_wall, ended = boundary and bool(wall(s, a, s2)), termination and bool(term(s, a, s2))
            if at_wall or ended:
                want, why = t + 1, "boundary" if at_wall else "termination"
                break
        assert (int(lasted[p]), cause[p]) == (want, why)
    assert len(set(cause)) >= 2  # the draws end particles in more than one way


def test_diagnose_held_out_refits_as_the_agent_did_and_switches_the_linear_part(
    capsys, two_episode_agent
):
    diagnose = _load_diagnose_script()
    agent = two_episode_agent
    rows = diagnose.held_out(agent)
    out = capsys.readouterr().out
    n1, n2 = (len(r) for r in agent.world.data["rew"])
    assert "the checkpoint's linear_features is False: SE)" in out
    assert f"\n| 1 | {n1} | {n2} steps |" in out
    assert agent.num_episodes == 2 and not agent.config.linear_features  # the agent untouched
    se, lin = rows[False], rows[True]
    assert [r["k"] for r in se] == [r["k"] for r in lin] == [1]
    assert se[0]["transitions"] == lin[0]["transitions"] == n1
    # k = 1 under the agent's own config is the agent's own first fit, from the same initial
    # hyperparameters, scored on episode 2 as the agent logged it before refitting
    logged = next(h for h in agent.history if h["episode"] == 2)
    for key in ("model/dynamics_one_step_rmse", "model/dynamics_one_step_nll"):
        assert se[0][key] == pytest.approx(logged[key], rel=1e-9)
    assert lin[0]["model/dynamics_one_step_rmse"] != se[0]["model/dynamics_one_step_rmse"]
    obs, nxt = agent.world.data["obs"][1], agent.world.data["next"][1]
    by_hand = np.mean(
        [se[0][f"model/dynamics_rmse/{i}"] / (nxt - obs)[:, i].std() for i in range(3)]
    )
    assert se[0]["relative_rmse"] == pytest.approx(by_hand)


def test_one_step_calibration_is_the_squared_error_over_the_epistemic_variance(
    two_episode_agent,
):
    world = two_episode_agent.world
    obs, act, nxt = (world.data[key][1] for key in ("obs", "act", "next"))
    ep = Episode(0.0, len(obs), obs, act, world.data["rew"][1], nxt, terminated=False)
    out = one_step_error(world, ep)
    for i in range(world.state_dim):  # point by point, from the posterior's own algebra
        x = torch.as_tensor(np.concatenate([obs, act], -1))
        mean, with_noise = world.dynamics.predict(x)
        noise_var = with_noise - world.dynamics.predict(x, include_noise=False)[1]
        ratios = []
        for t in range(len(obs)):
            err2 = float(mean[t, i] - nxt[t, i]) ** 2
            ratios.append(err2 / float(with_noise[t, i] - noise_var[t, i]))
        assert out[f"model/dynamics_calibration/{i}"] == pytest.approx(np.mean(ratios), rel=1e-9)
        assert 0.0 < out[f"model/dynamics_calibration/{i}"] < np.inf


def test_diagnose_held_out_switches_the_shared_covariance_and_prints_each_output(
    capsys, two_episode_agent
):
    diagnose = _load_diagnose_script()
    agent = two_episode_agent
    rows = diagnose.held_out(agent, "shared_covariance")
    out = capsys.readouterr().out
    assert "the checkpoint's shared_covariance is False: one per output)" in out
    assert "RMSE: one per output, multi-output" in out
    per_output, shared = rows[False], rows[True]
    logged = next(h for h in agent.history if h["episode"] == 2)
    for i in range(3):  # the agent's own form is its own first fit, as logged
        key = f"model/dynamics_calibration/{i}"
        assert per_output[0][key] == pytest.approx(logged[key], rel=1e-9)
        assert shared[0][key] != per_output[0][key]
        assert f"| 1 | {i} | {per_output[0][f'model/dynamics_rmse/{i}']:.4g}, " in out
    assert not agent.config.shared_covariance  # the agent untouched
    with pytest.raises(SystemExit, match="switches one of"):
        diagnose.held_out(agent, "features")


def test_diagnose_held_out_needs_two_episodes():
    from agents import BayesPolicySearchAgent

    diagnose = _load_diagnose_script()
    agent = BayesPolicySearchAgent("Pendulum-v1", _two_episode_config(), seed=0).learn(1)
    with pytest.raises(SystemExit, match="at least 2 real episodes"):
        diagnose.held_out(agent)


def test_held_out_errors_refuses_a_recalibrated_fit_it_cannot_reproduce(two_episode_agent):
    from bayes_policy_search.model_checks import held_out_errors

    with pytest.raises(ValueError, match="variance_recalibration=None"):
        held_out_errors(two_episode_agent.world, variance_recalibration=30)


def test_fitness_agreement_equals_a_candidate_by_candidate_loop(two_episode_agent):
    from bayes_policy_search.model_checks import fitness_agreement

    agent = two_episode_agent
    world, theta = agent.world, agent.policy.get_flat().detach()
    kw = dict(popsize=5, sigma=0.7, particles=3, draws=4)
    got = fitness_agreement(
        world, agent.policy, theta, generator=torch.Generator().manual_seed(3), **kw
    )
    # the slow version: the same draws, each candidate on its own, Spearman by its formula
    gen = torch.Generator().manual_seed(3)
    engine, _ = world.search_engines(agent.policy)
    eps = torch.randn(5, theta.numel(), generator=gen, dtype=torch.float64)
    cands = [theta.to(torch.float64) + 0.7 * e for e in eps]
    R = np.zeros((4, 5))
    for d in range(4):
        s0 = world.sample_start_states(3, gen)
        noise = engine.draw_noise(3, gen)
        for i, th in enumerate(cands):
            R[d, i] = float(engine.evaluate(th.reshape(1, -1), s0, noise).returns[0])
    ranks = R.argsort(1).argsort(1)
    rho = [
        1 - 6 * ((ranks[a] - ranks[b]) ** 2).sum() / (5 * (5**2 - 1))
        for a in range(4)
        for b in range(a + 1, 4)
    ]
    noise_var = np.mean([np.var(R[:, i] - R.mean(1), ddof=1) for i in range(5)])
    signal_var = max(np.var(R.mean(0), ddof=1) - noise_var / 4, 0.0)
    assert got["rank_agreement"] == pytest.approx(np.mean(rho))
    assert got["noise_sd"] == pytest.approx(np.sqrt(noise_var), rel=1e-6)
    assert got["signal_sd"] == pytest.approx(np.sqrt(signal_var), rel=1e-6, abs=1e-9)
    assert got["mean_fitness"] == pytest.approx(R.mean(), rel=1e-9)
    with pytest.raises(ValueError, match="draws >= 2"):
        fitness_agreement(world, agent.policy, theta, generator=gen, **{**kw, "draws": 1})


def test_diagnose_fitness_noise_prints_one_row_per_particle_count(capsys, two_episode_agent):
    diagnose = _load_diagnose_script()
    rows = diagnose.fitness_noise(two_episode_agent, [2, 3])
    out = capsys.readouterr().out
    assert len(rows) == 2 and "\n| 2 | " in out and "\n| 3 | " in out
    assert all(-1.0 <= r["rank_agreement"] <= 1.0 for r in rows)
    with pytest.raises(SystemExit, match="must be >= 1"):
        diagnose.fitness_noise(two_episode_agent, [0])
