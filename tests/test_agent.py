from __future__ import annotations

import dataclasses
import json
import math
import subprocess
import sys
from pathlib import Path

import gymnasium
import numpy as np
import pytest
import torch

from agents import BayesPolicySearchAgent
from bayes_policy_search import BPSConfig, thesis_config
from bayes_policy_search.evaluation import evaluate
from bayes_policy_search.optim.cmaes import CMAESConfig

ROOT = Path(__file__).resolve().parents[1]


def tiny(env_id="Pendulum-v1", **kw) -> BPSConfig:
    base = dict(
        episodes=2,
        horizon=5,
        particles=3,
        features=8,
        reward_features=8,
        fit_iterations=5,
        max_episode_steps=25,
        eval_episodes=1,
        eval_particles=4,
        cmaes=CMAESConfig(popsize=4, generations=2),
    )
    base.update(kw)
    if env_id in gymnasium.registry:
        return thesis_config(env_id, **base)
    return BPSConfig(env_id=env_id, **base)  # a user's env: no thesis settings


def test_learn_predict_save_load_round_trip(tmp_path):
    agent = BayesPolicySearchAgent("Pendulum-v1", tiny(), seed=3, tensorboard_log=tmp_path / "tb")
    assert agent.learn() is agent
    assert agent.num_episodes == 2 and len(agent.history) == 2
    obs = np.array([0.3, -0.9, 0.5], dtype=np.float32)
    a, state = agent.predict(obs)
    assert state is not None and a.shape == (1,) and -2 <= a[0] <= 2  # the belief travels
    agent.save(tmp_path / "agent.pt")
    loaded = BayesPolicySearchAgent.load(tmp_path / "agent.pt")
    batch = np.random.RandomState(0).uniform(-1, 1, size=(7, 3))
    assert np.array_equal(agent.predict(batch)[0], loaded.predict(batch)[0])
    x = torch.as_tensor(np.random.RandomState(1).uniform(-1, 1, size=(5, 4)))
    m1, v1 = agent.world.dynamics.predict(x)
    m2, v2 = loaded.world.dynamics.predict(x)
    assert torch.equal(m1, m2) and torch.equal(v1, v2)
    # loading continues where it stopped: one more episode runs
    loaded.learn(3)
    assert loaded.num_episodes == 3


def test_same_seed_same_returns():
    runs = []
    for _ in range(2):
        agent = BayesPolicySearchAgent("Pendulum-v1", tiny(eval_episodes=0), seed=11).learn()
        runs.append([h["return"] for h in agent.history])
    assert runs[0] == runs[1]


def test_known_reward_and_ablations_run():
    for kw in (dict(reward="known"), dict(belief_tracking=False), dict(belief_input=False)):
        agent = BayesPolicySearchAgent("Pendulum-v1", tiny(eval_episodes=0, **kw), seed=0)
        agent.learn()
        assert np.isfinite(agent.history[-1]["return"])


def test_sb3_evaluate_policy_accepts_agent():
    from stable_baselines3.common.evaluation import evaluate_policy

    agent = BayesPolicySearchAgent("Pendulum-v1", tiny(eval_episodes=0), seed=0).learn()
    env = gymnasium.wrappers.TimeLimit(gymnasium.make("Pendulum-v1").unwrapped, 25)
    mean, std = evaluate_policy(agent, env, n_eval_episodes=2)
    assert np.isfinite(mean) and np.isfinite(std)


def test_harness_reports_fixed_seed_returns():
    agent = BayesPolicySearchAgent("Pendulum-v1", tiny(eval_episodes=0), seed=0).learn()
    r1 = evaluate(agent, agent.env, episodes=2, max_steps=25)
    r2 = evaluate(agent, agent.env, episodes=2, max_steps=25)
    assert r1.returns == r2.returns and len(r1.returns) == 2


@pytest.mark.parametrize(
    ("env", "config", "match"),
    [
        ("CartPole-v1", None, "Box"),
        ("Pendulum-v2", None, "Pendulum-v1"),
    ],
)
def test_bad_env(env, config, match):
    with pytest.raises(ValueError, match=match):
        BayesPolicySearchAgent(env, config)


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("horizon", 0),
        ("particles", 0),
        ("features", 0),
        ("episodes", 0),
        ("gamma", 1.5),
        ("reward", "magic"),
        ("random_episodes", 9),
        ("max_snr", 0.5),
        ("max_lengthscale", float("nan")),
    ],
)
def test_bad_config_values(field, value):
    with pytest.raises(ValueError, match=field):
        thesis_config("Pendulum-v1", **{field: value})


@pytest.mark.parametrize(
    ("overrides", "match"),
    [
        (dict(keep_incumbent=False, incumbent_margin=2.0), "incumbent_margin applies to"),
        (dict(keep_incumbent=False, incumbent_own_fit=True), "incumbent_own_fit applies to"),
        (dict(belief_input=False, incumbent_own_fit=True), "belief_input=False gives"),
    ],
)
def test_incumbent_options_without_what_they_act_on_are_refused(overrides, match):
    with pytest.raises(ValueError, match=match):
        thesis_config("Pendulum-v1", **overrides)


def test_turning_the_check_off_drops_the_tasks_own_settings_of_it():
    """Pendulum's incumbent_margin and InvertedPendulum's incumbent_tolerance are the task's,
    not the user's: keep_incumbent=False takes them away with the check, where the same given
    by the user is refused (above)."""
    pendulum = thesis_config("Pendulum-v1")
    assert pendulum.incumbent_margin == 2.0
    off = thesis_config("Pendulum-v1", keep_incumbent=False)
    assert not off.keep_incumbent and off.incumbent_margin == 0.0
    assert off.particles == pendulum.particles  # the task's other settings stay
    ip = thesis_config("InvertedPendulumBulletEnv-v0", keep_incumbent=False)
    assert ip.incumbent_tolerance == 0.0


def test_bad_popsize():
    with pytest.raises(ValueError, match="popsize"):
        CMAESConfig(popsize=0)


class PointMass(gymnasium.Env):
    """A user env the library knows nothing about: push a 1-D point mass to the origin."""

    observation_space = gymnasium.spaces.Box(-10.0, 10.0, (2,), np.float64)
    action_space = gymnasium.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.state = self.np_random.uniform(-1, 1, size=2)
        self.t = 0
        return self.state.copy(), {}

    def step(self, action):
        x, v = self.state
        v = v + 0.1 * float(np.clip(action[0], -1, 1))
        x = x + 0.1 * v
        self.state = np.array([x, v])
        self.t += 1
        return self.state.copy(), -(x**2), False, self.t >= 20, {}


def test_custom_env_with_and_without_reward_fn():
    with pytest.raises(ValueError, match="reward_fn"):
        BayesPolicySearchAgent(PointMass(), tiny("PointMass", reward="known"))
    agent = BayesPolicySearchAgent(
        PointMass(),
        tiny("PointMass", reward="known"),
        reward_fn=lambda s, a, s_next: -(s[..., 0] ** 2),
    ).learn()
    assert np.isfinite(agent.history[-1]["return"])
    assert BayesPolicySearchAgent(PointMass(), tiny("PointMass")).learn().num_episodes == 2


def test_corrupt_checkpoint_is_a_clear_error(tmp_path):
    bad = tmp_path / "agent.pt"
    bad.write_bytes(b"not a checkpoint at all")
    with pytest.raises(ValueError, match="not a bayes-policy-search checkpoint"):
        BayesPolicySearchAgent.load(bad)
    with pytest.raises(FileNotFoundError):
        BayesPolicySearchAgent.load(tmp_path / "missing.pt")


def test_nan_observation_in_predict():
    agent = BayesPolicySearchAgent("Pendulum-v1", tiny())
    with pytest.raises(ValueError, match="NaN"):
        agent.predict(np.array([np.nan, 0.0, 0.0]))
    with pytest.raises(ValueError, match="S=3"):
        agent.predict(np.zeros(4))


def tiny_train_cmd(logdir, episodes=2, generations=2, *extra):
    """A `scripts/train.py` command line with a tiny budget (shared with test_checkpoint)."""
    flags = {
        "--env": "Pendulum-v1",
        "--episodes": episodes,
        "--horizon": 4,
        "--particles": 3,
        "--features": 6,
        "--reward-features": 6,
        "--cmaes.popsize": 4,
        "--cmaes.generations": generations,
        "--eval-episodes": 1,
        "--logdir": logdir,
        "--workers": 1,  # one process: the tests run side by side (test_parallel: 2)
    }
    args = [str(x) for kv in flags.items() for x in kv]
    return [sys.executable, str(ROOT / "scripts" / "train.py"), *args, "--quiet", *extra]


def test_evaluate_is_the_logged_evaluation_after_a_reload(tmp_path):
    # episodes of max_episode_steps = 30, not the env's 200: training's evaluation and the
    # reloaded agent's run as long as a real episode, in lockstep on the same envs
    agent = BayesPolicySearchAgent("Pendulum-v1", tiny(max_episode_steps=30, eval_episodes=2))
    agent.learn()
    logged = agent.history[-1]["eval/mean_return"]
    assert agent.evaluate().mean == logged
    agent.save(tmp_path / "agent.pt")
    again = BayesPolicySearchAgent.load(tmp_path / "agent.pt")
    assert again.evaluate().mean == logged and len(again.evaluate(3).returns) == 3
    whole = evaluate(again, again.env, episodes=2)  # the env's own 200 steps: another task
    assert whole.mean < logged - 100
    for bad in (0, 1.5):
        with pytest.raises(ValueError, match="episodes must be an integer"):
            again.evaluate(bad)
    with pytest.raises(ValueError, match="eval_episodes is 0; pass episodes >= 1"):
        BayesPolicySearchAgent("Pendulum-v1", tiny(eval_episodes=0)).evaluate()


def test_train_script_smoke_and_tensorboard_scalars(tmp_path):
    cmd = tiny_train_cmd(
        tmp_path, 3, 2, "--keep-incumbent", "--incumbent-horizon", "6", "--restarts", "1"
    )
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    (run_dir,) = list(tmp_path.iterdir())
    config = json.loads((run_dir / "config.json").read_text())
    assert config["horizon"] == 4 and config["keep_incumbent"] and config["incumbent_horizon"] == 6
    assert config["restarts"] == 1
    assert (run_dir / "agent.pt").is_file()
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run_dir))
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    for tag in (
        "rollout/episode_return",
        "eval/mean_return",
        "model/dynamics_fit_nll",
        "cmaes/best_fitness",
        "time/fit_s",
        "rollout/imagined_return_H",
        "cmaes/kept_incumbent",
    ):
        assert tag in tags, tags
    assert [e.step for e in acc.Scalars("eval/mean_return")] == [1, 2, 3]
    assert [e.step for e in acc.Scalars("cmaes/kept_incumbent")] == [3]
    # the dashboard: layout, per-generation search curves, model pictures, hparams
    assert "custom_scalars__config__" in acc.Tags()["tensors"]
    assert [e.step for e in acc.Images("model/one_step")] == [2, 3]
    assert [e.step for e in acc.Images("model/imagined_trajectories")] == [2, 3]
    assert "_hparams_/session_start_info" in acc.PluginTagToContent("hparams")
    assert acc.Scalars("hparam/last_eval_return")[-1].step == 3
    gens = EventAccumulator(str(run_dir / "generations"))
    gens.Reload()
    # 2 epochs x 2 searches (warm start + 1 restart) x 2 generations, on one global counter
    assert [e.step for e in gens.Scalars("cmaes_gen/best")] == list(range(1, 9))


def test_train_script_bad_env_message(tmp_path):
    cmd = [
        sys.executable,
        str(ROOT / "scripts" / "train.py"),
        "--env",
        "Pendulum-v9",
        "--logdir",
        str(tmp_path),
        "--quiet",
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0 and "Pendulum-v1" in proc.stderr


@pytest.mark.slow
def test_pendulum_reaches_minus_200_within_4_episodes():
    agent = BayesPolicySearchAgent("Pendulum-v1", thesis_config("Pendulum-v1", episodes=4), seed=0)
    agent.learn()
    assert max(h["eval/mean_return"] for h in agent.history) >= -200


def test_visited_starts_mix_reset_draws_with_states_of_policy_episodes():
    agent = BayesPolicySearchAgent("Pendulum-v1", tiny(episodes=2, visited_starts=0.5), seed=0)
    agent.learn(1)  # the random episode only: no policy states yet, so Algorithm 2's draws
    random_states = {tuple(r) for r in agent.world.data["obs"][0].round(12).tolist()}
    assert not any(
        tuple(r) in random_states
        for r in agent.world.sample_start_states(40, agent.rollout_generator)
        .numpy()
        .round(12)
        .tolist()
    )
    agent.learn(2)  # and one policy episode (25 steps, H = 5)
    policy_obs = agent.world.data["obs"][1].round(12).tolist()
    late, early = ({tuple(r) for r in part} for part in (policy_obs[5:], policy_obs[:5]))
    s0 = agent.world.sample_start_states(40, agent.rollout_generator)
    rows = [tuple(r) for r in s0.numpy().round(12).tolist()]
    assert s0.shape == (40, 3) and s0.dtype == torch.float64
    # the last 20 are states of the policy episode at step H or later; the first 20 fresh
    # reset draws (continuous, so never equal to a visited state)
    assert all(r in late for r in rows[20:]) and not any(r in late for r in rows[:20])
    assert not any(r in early for r in rows)
    # a policy episode no longer than H gives no late states: every start is a reset draw
    agent.world.config = dataclasses.replace(agent.config, horizon=25)
    visited = late | early
    rows = agent.world.sample_start_states(40, agent.rollout_generator).numpy().round(12)
    assert not any(tuple(r) in visited for r in rows.tolist())
    with pytest.raises(ValueError, match="visited_starts"):
        tiny(visited_starts=1.5)


def test_refit_keeps_the_policy_that_ran():
    """After a policy episode the refit's new input statistics must not change the policy
    (CMA-ES warm-starts from it and the incumbent check defends it)."""
    agent = BayesPolicySearchAgent("Pendulum-v1", tiny(eval_episodes=0), seed=5)
    agent.learn(2)  # random episode, then one policy episode
    s = torch.as_tensor(np.random.RandomState(2).uniform(-1, 1, size=(9, 3)))
    e = torch.zeros(9, agent.world.belief_dim, dtype=torch.float64)
    before = agent.policy(s, e)
    mean_before = agent.policy.state_mean.clone()
    agent.world.fit()
    agent._normalise_policy_inputs()
    assert not torch.equal(agent.policy.state_mean, mean_before)  # the statistics moved
    torch.testing.assert_close(agent.policy(s, e), before, rtol=0, atol=1e-12)


def _judged_agent():
    """A Pendulum agent fitted to its random episode, set up for the incumbent check (the
    plain check: Pendulum's own incumbent_margin of 2 off, the tests below set what they
    test)."""
    config = tiny(
        reward="known", features=20, eval_particles=60, keep_incumbent=True, incumbent_horizon=30,
        incumbent_margin=0.0,
    )  # fmt: skip
    agent = BayesPolicySearchAgent("Pendulum-v1", config, seed=0)
    agent.learn(1)
    agent.world.fit()
    return agent, config, agent.policy.num_params


def _two_policies_on_the_same_draws():
    """A judged agent, two random policies (incumbent, candidate), the generator state the
    check will draw from, and both policies' particle returns on those draws (the slow,
    obvious judge the check is compared with)."""
    agent, _config, n = _judged_agent()
    gen = torch.Generator().manual_seed(4)
    inc, cand = torch.randn(2, n, generator=gen, dtype=torch.float64)
    state = agent.rollout_generator.get_state()
    engine = agent.world.rollout_engine(agent.policy, 30, agent.device)
    s0 = agent.world.sample_start_states(60, agent.rollout_generator)
    rets = engine.evaluate(
        torch.stack([inc, cand]), s0, engine.draw_noise(60, agent.rollout_generator)
    ).particle_returns
    return agent, engine, state, (inc, cand), rets


def _checks_at(agent, engine, state, worse, better, field, threshold):
    """The check of ``better`` against the incumbent ``worse`` with ``field`` at 0, just below
    and just above ``threshold``: the candidate wins, wins, loses. Yields the scalars."""
    import dataclasses

    for value, expect in ((0.0, better), (0.9 * threshold, better), (1.1 * threshold, worse)):
        agent.search.config = dataclasses.replace(agent.config, **{field: value})
        agent.rollout_generator.set_state(state)  # the draws the returns were judged on
        chosen, scalars = agent.search.incumbent_check(worse, better, engine)
        assert torch.equal(chosen, expect), (field, value)
        yield scalars


def test_incumbent_margin_counts_standard_errors_of_the_particle_wise_difference():
    agent, engine, state, (inc, cand), rets = _two_policies_on_the_same_draws()
    # a textbook paired SE of the particle-wise differences
    diff = (rets[1] - rets[0]).tolist()
    mean = sum(diff) / len(diff)
    se = math.sqrt(sum((d - mean) ** 2 for d in diff) / (len(diff) - 1) / len(diff))
    better, worse = (cand, inc) if mean > 0 else (inc, cand)
    z = abs(mean) / se  # how many standard errors the better one wins by
    for scalars in _checks_at(agent, engine, state, worse, better, "incumbent_margin", z):
        assert scalars["cmaes/incumbent_diff_se"] == pytest.approx(se, rel=1e-9)


def test_incumbent_tolerance_is_a_fraction_of_the_incumbents_imagined_return():
    agent, engine, state, (inc, cand), rets = _two_policies_on_the_same_draws()
    r_inc, r_cand = rets.mean(-1).tolist()
    better, worse = (cand, inc) if r_cand > r_inc else (inc, cand)
    r_better, r_worse = max(r_inc, r_cand), min(r_inc, r_cand)
    # with the worse one as incumbent, the better must win by more than tol * |its return|
    frac = (r_better - r_worse) / abs(r_worse)
    for scalars in _checks_at(agent, engine, state, worse, better, "incumbent_tolerance", frac):
        assert scalars["cmaes/incumbent_return"] == pytest.approx(r_worse, rel=1e-12)
    for bad in (-0.1, 1.0):
        with pytest.raises(ValueError, match="incumbent_tolerance must be in"):
            tiny(incumbent_tolerance=bad)
    with pytest.raises(ValueError, match="incumbent_tolerance applies to"):
        tiny(keep_incumbent=False, incumbent_tolerance=0.01)


def test_incumbent_bias_correction_adds_the_models_error_on_the_incumbents_own_episode():
    import dataclasses

    agent, engine, state, (inc, cand), rets = _two_policies_on_the_same_draws()
    r_inc, r_cand = rets.mean(-1).tolist()
    better, worse = (cand, inc) if r_cand > r_inc else (inc, cand)
    gap = abs(r_cand - r_inc)
    # the slow, obvious imagined return from the episode's start: after the check's draws
    # (60 starts, 60 noise draws), 60 more noise draws, every particle at that start
    s0 = torch.as_tensor(agent.world.data["obs"][-1][0])
    agent.rollout_generator.set_state(state)
    agent.world.sample_start_states(60, agent.rollout_generator)
    engine.draw_noise(60, agent.rollout_generator)
    noise = engine.draw_noise(60, agent.rollout_generator)
    own = float(engine.evaluate(worse.reshape(1, -1), s0.expand(60, -1), noise).returns[0])
    # (the engine passed in sets the horizon; the config's must fit the 25-step episodes)
    agent.search.config = dataclasses.replace(
        agent.config, incumbent_bias_correction=True, incumbent_horizon=20
    )
    for bias, expect in ((0.9 * gap, better), (1.1 * gap, worse)):
        agent.rollout_generator.set_state(state)
        chosen, scalars = agent.search.incumbent_check(
            worse, better, engine, last_episode=(s0, own + bias)
        )
        assert torch.equal(chosen, expect), bias
        assert scalars["cmaes/incumbent_bias"] == pytest.approx(bias, rel=1e-9)
        corrected = min(r_inc, r_cand) + bias
        assert scalars["cmaes/incumbent_return"] == pytest.approx(corrected, rel=1e-9)
    # the real return: the episode's discounted rewards over the check's horizon
    rew = agent.world.data["rew"][-1]
    start, real = agent.world.last_episode_return(20)
    assert torch.equal(start, s0)
    assert real == pytest.approx(sum(r * agent.config.gamma**t for t, r in enumerate(rew[:20])))
    # an episode shorter than the horizon: only where it ended at a termination that
    # imagined particles end at too
    assert agent.world.last_episode_return(len(rew) + 1) is None
    world = agent.world
    world.config = dataclasses.replace(world.config, imagined_termination=True)
    world.terminal_fn = lambda s, a, n: torch.zeros(s.shape[:-1], dtype=torch.bool)
    assert world.last_episode_return(len(rew) + 1) is None
    world.terminal_fn = lambda s, a, n: torch.ones(s.shape[:-1], dtype=torch.bool)
    assert world.last_episode_return(len(rew) + 1)[1] == pytest.approx(
        sum(r * agent.config.gamma**t for t, r in enumerate(rew))
    )
    agent.rollout_generator.set_state(state)
    _, scalars = agent.search.incumbent_check(worse, better, engine, last_episode=None)
    assert "cmaes/incumbent_bias" not in scalars and scalars["cmaes/incumbent_bias_skipped"]
    with pytest.raises(ValueError, match="incumbent_bias_correction applies to"):
        tiny(keep_incumbent=False, incumbent_bias_correction=True)
    with pytest.raises(ValueError, match="set incumbent_horizon <= 25"):
        tiny(incumbent_horizon=30, incumbent_bias_correction=True)
    # the env's own limit (Pendulum-v1: 200 steps), where max_episode_steps is not set
    late = tiny(max_episode_steps=None, incumbent_horizon=300, incumbent_bias_correction=True)
    with pytest.raises(ValueError, match="env's time limit ends episodes after 200"):
        BayesPolicySearchAgent("Pendulum-v1", late)


def test_incumbent_horizon_episode_is_the_episodes_decisions():
    # the thesis settings of Pendulum and InvertedPendulum check the whole episode
    for env_id in ("Pendulum-v1", "InvertedPendulumBulletEnv-v0"):
        assert thesis_config(env_id).incumbent_horizon == "episode"
    # the agent makes it the decisions of a real episode: the smaller of max_episode_steps
    # and the env's time limit (Pendulum-v1: 200), over the action repeat
    cases = (
        ({}, 25),
        ({"action_repeat": 5}, 5),
        ({"max_episode_steps": None}, 200),
        ({"max_episode_steps": None, "action_repeat": 2}, 100),
        ({"max_episode_steps": 400}, 200),
        ({"incumbent_horizon": 7}, 7),  # a number stays as given
    )
    for kw, steps in cases:
        agent = BayesPolicySearchAgent("Pendulum-v1", tiny(**kw))
        assert agent.config.incumbent_horizon == steps, kw
        assert agent.search.config.incumbent_horizon == steps
    # an episode of unknown length is refused, naming the fix
    from gymnasium.envs.classic_control import PendulumEnv

    config = tiny(None, max_episode_steps=None, incumbent_horizon="episode")
    with pytest.raises(ValueError, match="set max_episode_steps, or incumbent_horizon to a"):
        BayesPolicySearchAgent(PendulumEnv(), config)
    own = BayesPolicySearchAgent(PendulumEnv(), config.replace(max_episode_steps=30))
    assert own.config.incumbent_horizon == 30
    # a TimeLimit wrapper on an env without a spec is its time limit too
    limited = BayesPolicySearchAgent(gymnasium.wrappers.TimeLimit(PendulumEnv(), 40), config)
    assert limited.config.incumbent_horizon == 40
    for bad in ("whole", True, 2.5):
        with pytest.raises(ValueError, match="incumbent_horizon must be an integer"):
            tiny(incumbent_horizon=bad)
    # below the agent, the world model takes only a number
    from bayes_policy_search.seeding import Seeds
    from bayes_policy_search.world_model import WorldModel

    with pytest.raises(ValueError, match="resolve 'episode'"):
        WorldModel(3, 1, thesis_config("Pendulum-v1"), Seeds(0))


def test_incumbent_bias_correction_in_learn_is_logged_from_the_second_check_on():
    config = tiny(
        reward="known", features=20, eval_particles=20, incumbent_horizon=20,
        incumbent_bias_correction=True,
    )  # fmt: skip
    agent = BayesPolicySearchAgent("Pendulum-v1", config, seed=0)
    agent.learn(3)
    assert "cmaes/incumbent_bias" not in agent.history[1]  # no check after the random episode
    h = agent.history[2]
    assert math.isfinite(h["cmaes/incumbent_bias"])


def test_incumbent_check_keeps_the_policy_the_model_scores_higher():
    agent, _config, n = _judged_agent()
    still = torch.zeros(n, dtype=torch.float64)  # a = 0 everywhere
    spin = still.clone()
    spin[-1] = 10.0  # output bias: full torque one way, the pendulum spins up
    # the slow, obvious judge: many more particles than the check uses
    engine = agent.world.rollout_engine(agent.policy, 30, agent.device)
    g = torch.Generator().manual_seed(123)
    s0 = agent.world.sample_start_states(2000, agent.rollout_generator)
    truth = engine.evaluate(torch.stack([still, spin]), s0, engine.draw_noise(2000, g)).returns
    assert abs(float(truth[0] - truth[1])) > 10.0  # the premise: the model tells them apart
    better, worse = (still, spin) if truth[0] > truth[1] else (spin, still)
    kept, scalars = agent.search.incumbent_check(better, worse, engine)
    assert torch.equal(kept, better) and scalars["cmaes/kept_incumbent"] == 1.0
    assert scalars["cmaes/incumbent_return"] > scalars["cmaes/candidate_return"]
    taken, scalars = agent.search.incumbent_check(worse, better, engine)
    assert torch.equal(taken, better) and scalars["cmaes/kept_incumbent"] == 0.0
    # restarts are judged the same way: the better one wins from either side
    select = agent.search.select_restart
    chosen, scalars = select([[worse], [still.clone().fill_(0.3)], [better]], engine)
    assert torch.equal(chosen, better) and scalars["cmaes/took_restart"] == 1.0
    assert "cmaes/took_snapshot" not in scalars  # one vector per search: no snapshots
    chosen, scalars = select([[better], [worse]], engine)
    assert torch.equal(chosen, better) and scalars["cmaes/took_restart"] == 0.0
    assert scalars["cmaes/warm_search_return"] > scalars["cmaes/best_restart_return"]
    # a search's earlier snapshot is judged beside its reported vector, and can win
    chosen, scalars = select([[worse, better]], engine)
    assert torch.equal(chosen, better) and scalars["cmaes/took_snapshot"] == 1.0
    assert scalars["cmaes/took_restart"] == 0.0 and "cmaes/best_restart_return" not in scalars
    chosen, scalars = select([[worse, still.clone().fill_(0.3)], [better, worse]], engine)
    assert torch.equal(chosen, better) and scalars["cmaes/took_snapshot"] == 0.0
    assert scalars["cmaes/took_restart"] == 1.0
    # inside learn: no check in the first policy search (its incumbent would be the random
    # initial policy), then the chosen policy is the logged winner
    agent.learn(2)
    assert "cmaes/kept_incumbent" not in agent.history[-1]
    agent.learn(3)
    h = agent.history[-1]
    assert {"cmaes/incumbent_return", "cmaes/candidate_return"} <= set(h)
    assert h["cmaes/kept_incumbent"] == float(
        h["cmaes/incumbent_return"] > h["cmaes/candidate_return"]
    )
    with pytest.raises(ValueError, match="incumbent_horizon"):
        tiny(incumbent_horizon=0)
    with pytest.raises(ValueError, match="restarts"):
        tiny(restarts=-1)
    for bad in (-1.0, float("nan"), "2"):
        with pytest.raises(ValueError, match="incumbent_margin"):
            tiny(incumbent_margin=bad)
    # inside learn, with one restart: the kept policy is the logged winner of the restart check
    agent = BayesPolicySearchAgent(
        "Pendulum-v1", tiny(reward="known", keep_incumbent=False, restarts=1), seed=1
    )
    chosen = []
    select = agent.search.select_restart

    def recording(*args, **kwargs):
        out = select(*args, **kwargs)
        chosen.append((args, out[0]))
        return out

    agent.search.select_restart = recording
    agent.learn(2)
    (((pools, _engine, _starts), kept),) = chosen
    ((warm,), (restart,)) = pools  # one vector per search: no snapshots by default
    restarts = [restart]
    assert not torch.equal(warm, restart)  # two separate searches
    torch.testing.assert_close(agent.policy.get_flat(), kept, rtol=0, atol=0)
    h = agent.history[-1]
    took = h["cmaes/best_restart_return"] > h["cmaes/warm_search_return"]
    assert h["cmaes/took_restart"] == float(took)
    assert torch.equal(kept, restarts[0] if took else warm)


def test_snapshot_screen_keeps_each_searchs_best_then_judges_one_per_search():
    agent, config, n = _judged_agent()
    search = agent.search
    search.config = dataclasses.replace(
        config, cmaes=dataclasses.replace(config.cmaes, snapshots=2), snapshot_particles=40
    )
    engine = agent.world.rollout_engine(agent.policy, 30, agent.device)
    gen = torch.Generator().manual_seed(9)
    pools = [list(torch.randn(3, n, generator=gen, dtype=torch.float64)) for _ in range(2)]

    def returns(thetas, P):  # the slow, obvious judge: the same draws, one policy at a time
        s0 = search.sample_starts(P, search.generator)
        noise = engine.draw_noise(P, search.generator)
        return [float(engine.evaluate(t.reshape(1, -1), s0, noise).returns[0]) for t in thetas]

    state = search.generator.get_state()
    first = returns([t for p in pools for t in p], 40)
    picks = [int(np.argmax(first[:3])), int(np.argmax(first[3:]))]
    second = returns([pools[0][picks[0]], pools[1][picks[1]]], config.eval_particles)
    win = int(np.argmax(second))
    search.generator.set_state(state)
    calls = []
    judge = search.judge
    search.judge = lambda thetas, e, particles=None, starts=None: (
        calls.append((len(thetas), particles)) or judge(thetas, e, particles, starts)
    )
    chosen, scalars = search.select_restart(pools, engine)
    assert calls == [(6, 40), (2, None)]  # every vector on 40 particles, then one per search
    assert torch.equal(chosen, pools[win][picks[win]])
    assert scalars["cmaes/took_restart"] == float(win == 1)
    assert scalars["cmaes/took_snapshot"] == float(picks[win] != 0)
    assert scalars["cmaes/warm_search_return"] == pytest.approx(second[0], rel=1e-9)
    # one search: its first round decides, and no second round runs
    calls.clear()
    search.generator.set_state(state)
    chosen, scalars = search.select_restart(pools[:1], engine)
    assert calls == [(3, 40)]
    assert torch.equal(chosen, pools[0][picks[0]])
    assert scalars["cmaes/took_snapshot"] == float(picks[0] != 0)
    # no snapshots handed over (one vector per search): no first round
    calls.clear()
    search.select_restart([pools[0][:1], pools[1][:1]], engine)
    assert calls == [(2, None)]
    with pytest.raises(ValueError, match=r"snapshot_particles.*cmaes\.snapshots"):
        tiny(snapshot_particles=10)
    with pytest.raises(ValueError, match="snapshot_particles must be an integer >= 1"):
        tiny(snapshot_particles=0, cmaes=CMAESConfig(popsize=4, generations=2, snapshots=2))


@pytest.mark.parametrize("env_id", ["Pendulum-v1", "MountainCarContinuous-v0"])
def test_lockstep_evaluation_equals_one_episode_after_another(env_id):
    config = tiny(env_id, max_episode_steps=60, eval_episodes=0)
    agent = BayesPolicySearchAgent(env_id, config, seed=2)
    agent.learn()
    seeds = [5, 6, 7, 8]
    one_by_one = evaluate(agent, agent.env, seeds=seeds, max_steps=60)
    envs = [gymnasium.make(env_id) for _ in seeds]
    lockstep = evaluate(agent, agent.env, seeds=seeds, max_steps=60, envs=envs)
    assert len(set(one_by_one.returns)) == len(seeds)  # different episodes, not one repeated
    np.testing.assert_allclose(lockstep.returns, one_by_one.returns, rtol=1e-9, atol=1e-9)
    # the policy really saw each episode's own belief: after a few steps the embedding of
    # each lockstep row has moved from 0, each its own way
    obs = np.stack([gymnasium.make(env_id).reset(seed=s)[0] for s in seeds]).astype(np.float64)
    _, state = agent.predict(obs)
    for _ in range(3):
        obs = obs + 0.01
        _, state = agent.predict(obs, state, episode_start=np.zeros(len(seeds), bool))
    e = agent.world.embed(state.beliefs)
    assert e.shape == (len(seeds), agent.world.belief_dim) and float(e.abs().min()) > 0
    assert len({tuple(r) for r in e.numpy().round(12).tolist()}) == len(seeds)


def test_lockstep_episodes_end_separately():
    from bayes_policy_search.evaluation import run_episode, run_episodes_lockstep

    agent = BayesPolicySearchAgent("Pendulum-v1", tiny(eval_episodes=0), seed=0).learn()
    envs = [gymnasium.make("Pendulum-v1", max_episode_steps=k) for k in (3, 9, 5)]
    eps = run_episodes_lockstep(envs, agent, seeds=[1, 2, 3])
    assert [e.steps for e in eps] == [3, 9, 5]
    for env, seed, ep in zip(envs, [1, 2, 3], eps):
        ref = run_episode(env, agent, seed=seed)
        np.testing.assert_allclose(ep.rewards, ref.rewards, rtol=1e-10)
        np.testing.assert_allclose(ep.observations, ref.observations, rtol=1e-10)
    with pytest.raises(ValueError, match="distinct envs"):
        run_episodes_lockstep([envs[0], envs[0]], agent, seeds=[1, 2])


def _add_transition(agent, obs, act, rew, nxt):
    """One more real transition in the agent's data, as a one-step episode."""
    for key, value in (("obs", obs), ("act", act), ("next", nxt)):
        agent.world.data[key].append(value.numpy()[None])
    agent.world.data["rew"].append(np.array([rew]))
    agent.num_episodes += 1


HAND_SET = {"reward_prior": {}, "imagined_termination": False, "terminal_reward_scale": None}
"""MountainCar as before the terminal bonus: the seed code's hand-set reward prior."""


def test_reward_prior_check_switches_to_lml_once_a_reward_rejects_the_hand_set_prior(tmp_path):
    env_id = "MountainCarContinuous-v0"
    agent = BayesPolicySearchAgent(
        env_id, tiny(env_id, eval_episodes=0, **HAND_SET), seed=0
    )  # reward_prior_check=5, the default
    assert agent.config.reward_prior_check == 5.0
    agent.learn(1)  # the random episode: rewards -0.1 a^2, well inside the hand-set prior
    out = agent.world.fit()
    assert out["model/reward_prior_rejected"] == 0.0
    assert out["model/reward_prior_max_residual"] < 1.0
    assert not agent.world.reward_model.normalize_targets  # still the hand-set, raw-unit model
    hand_set_ls = agent.world.reward_model.features.log_lengthscale.detach().clone()

    # the slow version of the residual: one point at a time
    obs, act, rew, nxt = agent.world.dataset()
    xr = torch.cat([obs, act, nxt], -1)
    slow = 0.0
    for i in range(len(rew)):
        m, v = agent.world.reward_model.predict(xr[i : i + 1])
        slow = max(slow, abs(float(rew[i] - m[0, 0])) / math.sqrt(float(v[0, 0])))
    assert out["model/reward_prior_max_residual"] == pytest.approx(slow, rel=1e-9)

    # a goal transition (+100) the hand-set model cannot explain
    _add_transition(agent, obs[-1], act[-1], 100.0, nxt[-1])
    out = agent.world.fit()
    assert out["model/reward_prior_max_residual"] > 5.0
    assert out["model/reward_prior_rejected"] == 1.0
    assert agent.world.reward_model.normalize_targets  # LML-fitted, standardised targets
    ls = agent.world.reward_model.features.log_lengthscale.detach()
    assert not torch.equal(ls, hand_set_ls)
    assert "model/reward_prior_max_residual" not in agent.world.fit()  # stays rejected

    agent.save(tmp_path / "agent.pt")
    loaded = BayesPolicySearchAgent.load(tmp_path / "agent.pt")
    assert loaded.world.prior_rejected and loaded.world.reward_model.normalize_targets
    torch.testing.assert_close(
        loaded.world.reward_model.predict(xr), agent.world.reward_model.predict(xr)
    )

    # off (None) keeps the hand-set hyperparameters whatever the data
    agent = BayesPolicySearchAgent(
        env_id, tiny(env_id, eval_episodes=0, reward_prior_check=None, **HAND_SET), seed=0
    )
    agent.learn(1)
    _add_transition(agent, obs[-1], act[-1], 100.0, nxt[-1])
    out = agent.world.fit()
    assert "model/reward_prior_max_residual" not in out
    assert (
        out["model/reward_prior_rejected"] == 0.0 and not agent.world.reward_model.normalize_targets
    )


@pytest.mark.parametrize("value", [0.0, -1.0, float("nan"), float("inf"), "5", True])
def test_bad_reward_prior_check(value):
    with pytest.raises(ValueError, match="reward_prior_check"):
        thesis_config("MountainCarContinuous-v0", reward_prior_check=value)


def _train_module():
    import importlib.util

    spec = importlib.util.spec_from_file_location("train_script", ROOT / "scripts" / "train.py")
    train = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(train)
    return train


def test_train_script_flags_are_the_config_fields():
    train = _train_module()
    mc = ["--env", "MountainCarContinuous-v0"]
    _, cfg = train.parse_args(mc)
    assert cfg == thesis_config("MountainCarContinuous-v0")  # the task's thesis defaults
    assert train.parse_args([*mc, "--reward-prior-check", "3"])[1].reward_prior_check == 3.0
    assert train.parse_args([*mc, "--reward-prior-check", "None"])[1].reward_prior_check is None
    _, cfg = train.parse_args(
        [*mc, "--cmaes.popsize", "5", "--hidden", "4", "4", "--episodes", "6"]
    )
    assert cfg.cmaes.popsize == 5 and cfg.hidden == (4, 4) and cfg.episodes == 6
    _, cfg = train.parse_args(["--no-belief-tracking", "--imagined-termination", "True"])
    assert cfg.belief_tracking is False and cfg.imagined_termination is True
    _, cfg = train.parse_args(["--env", "Pendulum-v1", "--no-keep-incumbent"])  # its margin goes
    assert cfg == thesis_config("Pendulum-v1", keep_incumbent=False)
    # every field of the config is a flag, nested ones with their prefix
    import dataclasses

    help_text = subprocess.run(  # the nested flags show where the task has a hand-set prior
        [sys.executable, str(ROOT / "scripts" / "train.py"), *mc, "--reward-prior.noise-std",
         "1", "--help"],
        capture_output=True, text=True, timeout=120,
    ).stdout  # fmt: skip
    for f in dataclasses.fields(BPSConfig):
        if f.name not in ("cmaes", "reward_prior"):
            assert "--" + f.name.replace("_", "-") in help_text, f.name
    assert "--cmaes.popsize" in help_text and "--reward-prior.lengthscale" in help_text
    # a task without a hand-set prior (reward_prior None) gets one from its fields' flags
    assert thesis_config("MountainCarContinuous-v0").reward_prior is None
    _, cfg = train.parse_args([*mc, "--reward-prior.lengthscale", "2"])
    assert cfg.reward_prior.lengthscale == 2.0 and cfg.reward_prior.prior_std == 500.0
    with pytest.raises(SystemExit):
        train.parse_args([*mc, "--reward-prior-check", "0"])  # the config's own check
    with pytest.raises(SystemExit):
        train.parse_args(["--shared-covariance", "no"])  # no string booleans


@pytest.mark.parametrize(
    "flags",
    [
        ["--agent", "pilco", "--policy-iterations", "2", "--gp-iterations", "2"],
        ["--agent", "deep_pilco", "--model-steps", "5", "--policy-steps", "2"],
    ],
)
def test_train_script_runs_the_pilco_baselines(tmp_path, flags):
    tiny_flags = ["--episodes", "2", "--horizon", "5", "--eval-episodes", "1", "--quiet"]
    cmd = [sys.executable, str(ROOT / "scripts" / "train.py"), *flags, *tiny_flags]
    cmd += ["--logdir", str(tmp_path)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    (run_dir,) = list(tmp_path.iterdir())
    assert (run_dir / "agent.pt").is_file() and (run_dir / "config.json").is_file()


def test_random_episode_holds_each_action_for_random_action_hold_steps():
    held = BayesPolicySearchAgent("Pendulum-v1", tiny(episodes=1, random_action_hold=4), seed=3)
    acts = held.learn().world.data["act"][0][:, 0]  # 25 steps
    blocks = [acts[i : i + 4] for i in range(0, len(acts), 4)]
    assert all(np.all(b == b[0]) for b in blocks)  # constant within each block of 4
    assert len({float(b[0]) for b in blocks}) == len(blocks)  # a fresh draw per block
    plain = BayesPolicySearchAgent("Pendulum-v1", tiny(episodes=1), seed=3).learn()
    # the first draw of the stream is the same; hold 1 draws afresh every step
    np.testing.assert_array_equal(plain.world.data["act"][0][0], held.world.data["act"][0][0])
    assert len(set(plain.world.data["act"][0][:, 0].tolist())) == 25
    with pytest.raises(ValueError, match="random_action_hold must be an integer >= 1"):
        tiny(random_action_hold=0)


def test_train_script_stops_after_a_swallowed_interrupt():
    """A SIGTERM whose KeyboardInterrupt Python swallowed (raised inside a weakref callback,
    seen in a CI run: the run went on and exited 0) stops the run at the next callback."""
    train = _train_module()
    progress = train.make_progress(True, 0.0)
    progress("episode", {})  # no signal: nothing happens
    train._INTERRUPTED.append(15)
    with pytest.raises(KeyboardInterrupt):
        progress("episode", {})
