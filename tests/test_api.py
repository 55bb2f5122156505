"""The user surface: tasks, configs, user functions and policies get exactly what was asked."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest
import torch
from torch import nn

from agents import BayesPolicySearchAgent, persistence
from bayes_policy_search import BPSConfig, ModulePolicy, Task, thesis_config
from bayes_policy_search.envs.rewards import bullet_rail_end
from bayes_policy_search.seeding import STREAMS, Seeds
from tests.test_agent import PointMass, tiny


def _point_reward(s, a, s_next):
    return -(s[..., 0] ** 2)


def test_reward_fn_means_the_reward_is_known_and_is_used():
    calls = []

    def reward(s, a, s_next):
        calls.append(s.shape)
        return _point_reward(s, a, s_next)

    agent = BayesPolicySearchAgent(PointMass(), tiny("PointMass"), reward_fn=reward)
    assert agent.config.reward == "known" and agent.world.reward_model is None
    agent.learn()
    assert calls  # the rollouts called the user's function
    with pytest.raises(ValueError, match="reward_fn was given"):
        BayesPolicySearchAgent(PointMass(), tiny("PointMass", reward="learned"), reward_fn=reward)
    # without one the reward is learned, and a thesis task keeps learning its reward
    assert BayesPolicySearchAgent(PointMass(), tiny("PointMass")).config.reward == "learned"
    assert BayesPolicySearchAgent("Pendulum-v1", tiny()).config.reward == "learned"


def test_terminal_fn_ends_imagined_rollouts_unless_the_config_says_no():
    def done(s, a, s_next):
        return s_next[..., 0].abs() > 5.0

    agent = BayesPolicySearchAgent(PointMass(), tiny("PointMass"), terminal_fn=done)
    assert agent.config.imagined_termination is True
    engine = agent.world.rollout_engine(agent.policy, 3, agent.device)
    assert engine.terminal_fn is done
    with pytest.raises(ValueError, match="terminal_fn was given"):
        BayesPolicySearchAgent(
            PointMass(), tiny("PointMass", imagined_termination=False), terminal_fn=done
        )
    with pytest.raises(ValueError, match="no termination function is known"):
        BayesPolicySearchAgent(PointMass(), tiny("PointMass", imagined_termination=True))
    # MountainCar's settings end particles at its goal (its terminal bonus needs it);
    # Pendulum, which never terminates, keeps the thesis's endless rollouts
    mc = BayesPolicySearchAgent("MountainCarContinuous-v0", tiny("MountainCarContinuous-v0"))
    assert mc.config.imagined_termination is True and mc.config.terminal_reward_scale == 100
    pendulum = BayesPolicySearchAgent("Pendulum-v1", tiny("Pendulum-v1"))
    assert pendulum.config.imagined_termination is False


def test_the_bullet_rail_ends_end_imagined_particles_unless_the_config_says_no(tmp_path):
    ip = "InvertedPendulumBulletEnv-v0"
    agent = BayesPolicySearchAgent(ip, tiny(ip))
    assert agent.config.imagined_boundary is True
    assert agent.world.rollout_engine(agent.policy, 3, agent.device).boundary_fn is bullet_rail_end
    off = BayesPolicySearchAgent(ip, tiny(ip, imagined_boundary=False))
    assert off.world.rollout_engine(off.policy, 3, off.device).boundary_fn is None
    assert BayesPolicySearchAgent("Pendulum-v1", tiny()).config.imagined_boundary is False
    with pytest.raises(ValueError, match="no boundary function is known"):
        BayesPolicySearchAgent("Pendulum-v1", tiny(imagined_boundary=True))
    x = torch.tensor([0.99, 1.0, -1.0, -0.5, 1.2], dtype=torch.float64)
    s_next = torch.stack([x] + [torch.zeros_like(x)] * 4, -1)
    assert bullet_rail_end(None, None, s_next).tolist() == [False, True, True, False, True]
    # a checkpoint saved before the field existed reloads as it was trained: no boundary
    path = tmp_path / "agent.pt"
    agent.save(path)
    state = persistence.read_checkpoint(path)
    del state["config"]["imagined_boundary"]
    state["config_hash"] = persistence.config_hash(state["config"])
    persistence.atomic_save(state, path)
    assert BayesPolicySearchAgent.load(path).config.imagined_boundary is False


def test_the_dynamics_fit_leaves_out_the_transitions_that_reach_the_boundary():
    def wall(s, a, s_next):
        return s_next[..., 1] > 0.0

    cfg = tiny("PointMass", imagined_boundary=True)
    agent = BayesPolicySearchAgent(PointMass(), cfg, boundary_fn=wall, seed=0)
    agent.learn(1)
    world = agent.world
    obs, act, _, nxt = world.dataset()
    mid = float(nxt[:, 0].median())  # a wall that some of the random episode's steps reach

    def wall_here(s, a, s_next):
        return s_next[..., 0] > mid

    world.boundary_fn = wall_here
    flagged = wall_here(obs, act, nxt)
    assert 0 < int(flagged.sum()) < len(flagged)
    out = world.fit()
    assert out["model/dynamics_boundary_steps"] == float(flagged.sum())
    x = torch.cat([obs, act], -1)
    with_boundary = world.dynamics.predict(x)[0]
    means = []
    for rows in (~flagged, slice(None)):  # fresh models of the same seed: kept steps, all steps
        fresh = BayesPolicySearchAgent(PointMass(), cfg, boundary_fn=wall, seed=0).world.dynamics
        fresh.fit(x[rows], nxt[rows], iterations=agent.config.fit_iterations)
        means.append(fresh.predict(x)[0])
    torch.testing.assert_close(means[0], with_boundary, rtol=0, atol=0)
    assert not torch.allclose(means[1], with_boundary)
    # a boundary_fn given with the boundary off is not ignored: an error
    off_cfg = tiny("PointMass", imagined_boundary=False)
    with pytest.raises(ValueError, match="boundary_fn was given but"):
        BayesPolicySearchAgent(PointMass(), off_cfg, boundary_fn=wall, seed=0)
    # off, every transition is fitted
    off = BayesPolicySearchAgent(PointMass(), off_cfg, seed=0)
    off.learn(1)
    assert "model/dynamics_boundary_steps" not in off.world.fit()
    assert bool(off.world.smooth_steps(obs, act, nxt).all())


def test_a_config_for_another_env_is_refused():
    with pytest.raises(ValueError, match="config is for 'Pendulum-v1' but the env is"):
        BayesPolicySearchAgent("MountainCarContinuous-v0", thesis_config("Pendulum-v1"))
    # a config without an env id fits any env, and is resolved to it
    agent = BayesPolicySearchAgent("Pendulum-v1", BPSConfig(episodes=2, eval_episodes=0))
    assert agent.config.env_id == "Pendulum-v1" and agent.config.reward_inputs == "sa"


def test_task_object_with_user_functions():
    task = Task.from_env(PointMass(), reward_fn=_point_reward)
    assert task.user_reward and task.env_factory is None and not task.can_make_env
    # a Task with a factory is an env the agent can rebuild (lockstep evaluation envs)
    task = Task("PointMass", reward_fn=_point_reward, user_reward=True, env_factory=PointMass)
    agent = BayesPolicySearchAgent(task, tiny("PointMass", eval_episodes=3))
    assert agent.config.reward == "known" and isinstance(agent.env, PointMass)
    agent.learn(1)
    assert len(agent._eval_envs) == 3 and agent.env not in agent._eval_envs


def test_random_streams_never_coincide():
    draws = {}
    for seed in (0, 1, 7, 8):
        seeds = Seeds(seed)
        for name in STREAMS:
            g = seeds.torch(name)
            draws[(seed, name)] = tuple(torch.randn(8, generator=g, dtype=torch.float64).tolist())
        draws[(seed, "numpy")] = tuple(seeds.numpy("random_actions").randn(8).tolist())
        draws[(seed, "episodes")] = tuple(float(seeds.episode_seed(i)) for i in range(8))
    values = list(draws.values())
    assert len(set(values)) == len(values)  # no two streams, of one seed or of s and s+1
    flat = [v for row in values for v in row]
    assert len(set(flat)) == len(flat)  # not even shifted copies of each other
    with pytest.raises(ValueError, match="seed"):
        Seeds(-1)
    with pytest.raises(ValueError, match="seed"):
        Seeds(1.5)


def test_policy_weights_and_random_features_come_from_different_streams():
    agent = BayesPolicySearchAgent("Pendulum-v1", tiny())
    theta = agent.policy.get_flat()
    freqs = agent.world.dynamics.features.omega.reshape(-1)
    n = min(len(theta), len(freqs))
    assert not torch.isclose(theta[:n], freqs[:n].to(theta.dtype)).any()


def test_embedding_projection_is_saved_not_redrawn(tmp_path):
    agent = BayesPolicySearchAgent("Pendulum-v1", tiny(eval_episodes=0)).learn()
    emb = agent.world.embedding
    with torch.no_grad():
        emb.mean_proj0.mul_(3.0)  # no redraw from the seed can reproduce this
    agent.save(tmp_path / "a.pt")
    loaded = BayesPolicySearchAgent.load(tmp_path / "a.pt")
    for name, buf in emb.named_buffers():
        assert torch.equal(buf, dict(loaded.world.embedding.named_buffers())[name]), name


def test_predict_carries_the_belief_and_episode_start_resets_it():
    agent = BayesPolicySearchAgent("Pendulum-v1", tiny(eval_episodes=0)).learn()
    obs = np.array([[0.9, 0.1, 0.3], [0.1, 0.9, -0.2]])
    a0, state = agent.predict(obs)
    e0 = agent.world.embed(state.beliefs).clone()
    _, state = agent.predict(obs + 0.05, state)  # continues: one update per row
    e1 = agent.world.embed(state.beliefs).clone()
    assert not torch.allclose(e0, e1)
    _, state = agent.predict(obs, state, episode_start=np.array([True, False]))
    e2 = agent.world.embed(state.beliefs)
    torch.testing.assert_close(e2[0], e0[0])  # row 0 started afresh
    assert not torch.allclose(e2[1], e1[1])  # row 1 took another update
    fresh, _ = agent.predict(obs)
    np.testing.assert_array_equal(fresh, a0)  # state=None: a fresh belief, no leftovers
    with pytest.raises(ValueError, match="state must be"):
        agent.predict(obs[:1], state)


class ReLUPolicy(nn.Module):
    """A policy written the ordinary way: two hidden ReLU layers on the state and belief."""

    def __init__(self, state_dim: int, belief_dim: int, action_dim: int) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(state_dim + belief_dim, 16),
            nn.ReLU(),
            nn.Linear(16, 16),
            nn.ReLU(),
            nn.Linear(16, action_dim),
        )

    def forward(self, s, e=None):
        x = s if e is None else torch.cat([s, e], -1)
        return torch.tanh(self.net(x))


def test_module_policy_population_forward_equals_per_candidate_forward():
    torch.manual_seed(0)
    pol = ModulePolicy(ReLUPolicy(2, 3, 1).double(), 2, 1, 3, -1.0, 1.0)
    thetas = torch.randn(5, pol.num_params, dtype=torch.float64)
    s = torch.randn(5, 4, 2, dtype=torch.float64)
    e = torch.rand(5, 4, 3, dtype=torch.float64)
    batched = pol.population_forward(thetas, s, e)
    for c in range(5):
        pol.set_flat(thetas[c])
        torch.testing.assert_close(batched[c], pol(s[c], e[c]), rtol=1e-12, atol=1e-12)
    assert torch.equal(pol.get_flat(), thetas[4])


def test_module_policy_errors():
    class StateOnly(nn.Module):
        def __init__(self):
            super().__init__()
            self.lin = nn.Linear(2, 1)

        def forward(self, s):
            return self.lin(s)

    with pytest.raises(ValueError, match="belief embedding"):
        ModulePolicy(StateOnly(), 2, 1, 3, -1.0, 1.0)
    pol = ModulePolicy(StateOnly(), 2, 1, 0, -1.0, 1.0)  # belief input off: fine
    assert pol(torch.full((1, 2), 1e9)).abs().max() <= 1.0  # clipped to the action box
    with pytest.raises(ValueError, match="nn\\.Module"):
        BayesPolicySearchAgent(PointMass(), tiny("PointMass"), policy=object())


def test_user_module_policy_learns_a_custom_task():
    """A two-hidden-layer ReLU module learns PointMass (own env, own reward) in 3 episodes."""
    torch.manual_seed(0)
    config = tiny(
        "PointMass", episodes=3, horizon=20, particles=8, features=30, max_episode_steps=None,
        eval_episodes=4, cmaes={"popsize": 12, "generations": 15}, fit_iterations=30,
    )  # fmt: skip
    agent = BayesPolicySearchAgent(
        PointMass(), config, seed=0, reward_fn=_point_reward, policy=ReLUPolicy(2, 2, 1).double()
    ).learn()
    assert isinstance(agent.policy, ModulePolicy)
    evals = [h["eval/mean_return"] for h in agent.history]

    class Zero:
        def predict(self, obs, state=None, episode_start=None, deterministic=True):
            return np.zeros(1, np.float32), None

    from bayes_policy_search.evaluation import evaluate

    do_nothing = evaluate(Zero(), PointMass(), episodes=4).mean
    assert evals[-1] > do_nothing + 1.0, (evals, do_nothing)


def test_gymnasium_make_kwargs_task_runs():
    task = Task.from_env(gymnasium.make("Pendulum-v1", g=12.0))
    assert task.make_kwargs["g"] == 12.0 and task.make_env().unwrapped.g == 12.0


def test_readme_library_example_runs_and_learns(tmp_path, monkeypatch):
    """The README's library example, executed as written (in a scratch directory)."""
    from pathlib import Path

    text = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    block = text.split("<!-- example:library -->")[1].split("<!-- /example:library -->")[0]
    code = block.split("```python")[1].split("```")[0]
    monkeypatch.chdir(tmp_path)
    namespace: dict = {"__name__": "readme_example"}
    exec(compile(code, "README.md", "exec"), namespace)
    agent = namespace["agent"]
    assert isinstance(agent.policy, ModulePolicy) and agent.config.reward == "known"
    assert agent.config.imagined_termination is True
    assert (tmp_path / "point_mass.pt").is_file()

    class Zero:
        def predict(self, obs, state=None, episode_start=None, deterministic=True):
            return np.zeros(1, np.float32), None

    from bayes_policy_search.evaluation import evaluate

    do_nothing = evaluate(Zero(), namespace["PointMass"](), episodes=4).mean
    assert agent.history[-1]["eval/mean_return"] > do_nothing + 1.0


def test_feature_sampling_reaches_both_models():
    agent = BayesPolicySearchAgent("Pendulum-v1", tiny(feature_sampling="qmc"))
    assert agent.world.dynamics.features.sampling == "qmc"
    assert agent.world.reward_model.features.sampling == "qmc"
    iid = BayesPolicySearchAgent("Pendulum-v1", tiny())
    assert iid.world.dynamics.features.sampling == "iid"
    assert not torch.equal(agent.world.dynamics.features.omega, iid.world.dynamics.features.omega)


class _OnePerStep(gymnasium.Wrapper):
    """A user's wrapper gymnasium cannot recreate from the spec (no RecordConstructorArgs):
    the reward is 1 per step."""

    def step(self, action):
        obs, _, term, trunc, info = self.env.step(action)
        return obs, 1.0, term, trunc, info


def test_a_wrapped_env_is_evaluated_with_its_wrappers():
    """Evaluation runs on the env the user gave, wrappers included: one gymnasium can rebuild
    (ClipReward records its arguments) in fresh envs, one it cannot on the env itself."""
    config = tiny(eval_episodes=2, max_episode_steps=25)
    clipped = gymnasium.wrappers.ClipReward(gymnasium.make("Pendulum-v1"), 0.5, 1.0)
    agent = BayesPolicySearchAgent(clipped, config, seed=0)
    assert agent.task.can_make_env
    agent.learn()
    assert [h["eval/mean_return"] for h in agent.history] == [12.5, 12.5]  # 25 steps x 0.5
    agent = BayesPolicySearchAgent(_OnePerStep(gymnasium.make("Pendulum-v1")), config, seed=0)
    assert not agent.task.can_make_env
    with pytest.raises(ValueError, match="cannot be recreated from its spec"):
        agent.task.make_env()
    agent.learn()
    assert [h["eval/mean_return"] for h in agent.history] == [25.0, 25.0]
    from agents import DDPGAgent

    with pytest.raises(ValueError, match="pass eval_env="):
        DDPGAgent(_OnePerStep(gymnasium.make("Pendulum-v1")))


def test_load_asks_again_for_what_a_checkpoint_cannot_hold(tmp_path):
    """A checkpoint holds no code or env objects: an agent built from the user's reward,
    env object or policy module does not load without them (rather than on the task's own)."""
    config = tiny(eval_episodes=0)
    g5 = gymnasium.make("Pendulum-v1", g=5.0)
    built = {
        "reward_fn": ({"reward_fn": _point_reward}, "Pendulum-v1", "pass reward_fn="),
        "env": ({}, g5, r"pass env= \(Pendulum-v1 with kwargs \{'g': 5.0\}\)"),
        "policy": ({"policy": ReLUPolicy(3, 3, 1).double()}, "Pendulum-v1", "pass policy="),
    }
    for name, (kwargs, env, message) in built.items():
        agent = BayesPolicySearchAgent(env, config, seed=0, **kwargs).learn(1)
        agent.save(tmp_path / f"{name}.pt")
        with pytest.raises(ValueError, match=message) as e:
            BayesPolicySearchAgent.load(tmp_path / f"{name}.pt")
        assert "\n" not in str(e.value)
        again = {"env": gymnasium.make("Pendulum-v1", g=5.0)} if name == "env" else kwargs
        loaded = BayesPolicySearchAgent.load(tmp_path / f"{name}.pt", **again)
        assert loaded.history == agent.history
        if name == "env":
            assert loaded.env.unwrapped.g == 5.0
    loaded = BayesPolicySearchAgent.load(tmp_path / "reward_fn.pt", reward_fn=_point_reward)
    assert loaded.world.reward_fn is _point_reward
    plain = BayesPolicySearchAgent(gymnasium.make("Pendulum-v1"), config, seed=0).learn(1)
    plain.save(tmp_path / "plain.pt")
    assert BayesPolicySearchAgent.load(tmp_path / "plain.pt").history == plain.history


def test_a_nested_override_keeps_the_task_s_other_settings_of_it():
    task = Task("Pendulum-v1", settings={"horizon": 20, "cmaes": {"popsize": 32}})
    config = task.config(cmaes={"generations": 7})
    assert (config.cmaes.popsize, config.cmaes.generations, config.horizon) == (32, 7, 20)
    from bayes_policy_search.optim.cmaes import CMAESConfig

    whole = task.config(cmaes=CMAESConfig(generations=7))  # an object: exactly that object
    assert (whole.cmaes.popsize, whole.cmaes.generations) == (CMAESConfig().popsize, 7)
    assert task.config().cmaes.popsize == 32 and task.settings["cmaes"] == {"popsize": 32}


def test_a_malformed_made_from_record_is_a_one_line_error(tmp_path):
    agent = BayesPolicySearchAgent("Pendulum-v1", tiny(eval_episodes=0), seed=0).learn(1)
    agent.save(tmp_path / "a.pt")
    state = persistence.read_checkpoint(tmp_path / "a.pt")
    persistence.atomic_save({**state, "made_from": ["env"]}, tmp_path / "a.pt")
    with pytest.raises(ValueError, match="malformed made_from record"):
        BayesPolicySearchAgent.load(tmp_path / "a.pt")
