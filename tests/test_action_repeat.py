"""Action repeat (BPSConfig.action_repeat): the wrapper against stepping the env by hand, the
agent's episodes and evaluations against a hand-written loop, and the config's errors."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest
import torch

from agents import BayesPolicySearchAgent
from bayes_policy_search import BPSConfig, thesis_config
from bayes_policy_search.envs import ActionRepeat, ShapedRewardWrapper, with_action_repeat
from bayes_policy_search.evaluation import Episode, run_episode, run_episodes_lockstep
from bayes_policy_search.optim.cmaes import CMAESConfig
from bayes_policy_search.tasks import get_task, resolve_config


class Countdown(gymnasium.Env):
    """Terminates at step ``n``; the reward of step t is t, the observation [t, a]."""

    observation_space = gymnasium.spaces.Box(-np.inf, np.inf, (2,), np.float64)
    action_space = gymnasium.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def __init__(self, n: int = 5) -> None:
        self.n, self.t = n, 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return np.zeros(2), {}

    def step(self, action):
        self.t += 1
        obs = np.array([self.t, float(np.asarray(action).reshape(-1)[0])])
        return obs, float(self.t), self.t >= self.n, False, {}


def _by_hand(env: gymnasium.Env, actions: np.ndarray, k: int, seed: int):
    """The slow, obvious version: step the env k times per action, summing the rewards."""
    env.reset(seed=seed)
    out = []
    for a in actions:
        total, n, done = 0.0, 0, False
        for _ in range(k):
            obs, r, term, trunc, _ = env.step(a)
            total, n = total + float(r), n + 1
            if term or trunc:
                done = True
                break
        out.append((np.asarray(obs, dtype=np.float64), total, n, done))
        if done:
            break
    return out


@pytest.mark.parametrize("k", [1, 2, 3])
def test_wrapper_equals_stepping_the_env_by_hand(k):
    actions = np.random.RandomState(0).uniform(-2, 2, size=(12, 1)).astype(np.float32)
    expected = _by_hand(gymnasium.make("Pendulum-v1"), actions, k, seed=4)
    env = ActionRepeat(gymnasium.make("Pendulum-v1"), k)
    env.reset(seed=4)
    for a, (obs, total, n, _) in zip(actions, expected):
        got, r, term, trunc, info = env.step(a)
        assert np.array_equal(got, obs) and r == total and info["env_steps"] == n
        assert not term and not trunc


def test_wrapper_stops_where_the_env_terminates_and_sums_the_original_reward():
    env = ActionRepeat(Countdown(5), 2)
    env.reset(seed=0)
    steps = [env.step(np.array([0.5], np.float32)) for _ in range(3)]
    assert [s[1] for s in steps] == [1 + 2, 3 + 4, 5]  # the last call runs 1 step, not 2
    assert [s[4]["env_steps"] for s in steps] == [2, 2, 1]
    assert [s[2] for s in steps] == [False, False, True]
    shaped = ActionRepeat(ShapedRewardWrapper(Countdown(5), lambda s, a, s2: -s2[0]), 2)
    shaped.reset(seed=0)
    _, r, _, _, info = shaped.step(np.array([0.0], np.float32))
    assert r == -(1 + 2) and info["original_reward"] == 1 + 2


def test_with_action_repeat_leaves_k_1_unwrapped_and_refuses_bad_k():
    env = gymnasium.make("Pendulum-v1")
    assert with_action_repeat(env, 1) is env
    for k in (0, 1.5, True):
        with pytest.raises(ValueError, match="k must be an integer >= 1"):
            ActionRepeat(env, k)


def test_run_episode_counts_env_steps_alone_and_in_lockstep():
    rng = np.random.RandomState(0)
    ep = run_episode(ActionRepeat(Countdown(7), 3), None, seed=0, random_actions=rng)
    assert (ep.steps, ep.env_steps, ep.total_return) == (3, 7, float(sum(range(1, 8))))
    assert ep.step_env_steps.tolist() == [3, 3, 1]  # the env ended inside the last hold
    plain = run_episode(Countdown(7), None, seed=0, random_actions=rng)
    assert plain.steps == plain.env_steps == 7

    class Zero:
        def predict(self, obs, state=None, episode_start=None, deterministic=True):
            return np.zeros((len(obs), 1), np.float32), state

    eps = run_episodes_lockstep(
        [ActionRepeat(Countdown(n), 2) for n in (3, 6)], Zero(), seeds=[0, 1]
    )
    assert [(e.steps, e.env_steps) for e in eps] == [(2, 3), (3, 6)]
    assert [e.step_env_steps.tolist() for e in eps] == [[2, 1], [2, 2, 2]]


def tiny(**kw) -> BPSConfig:
    base = dict(
        episodes=2, horizon=5, particles=3, features=8, reward_features=8, fit_iterations=5,
        max_episode_steps=40, eval_episodes=2, eval_particles=4, action_repeat=2,
        cmaes=CMAESConfig(popsize=4, generations=2),
    )  # fmt: skip
    base.update(kw)
    return thesis_config("Pendulum-v1", **base)


def test_agent_holds_each_action_in_real_and_evaluation_episodes():
    agent = BayesPolicySearchAgent("Pendulum-v1", tiny(), seed=2).learn()
    obs, act, nxt = (agent.world.data[k] for k in ("obs", "act", "next"))
    # the models see one transition per held action: 20 per 40-step episode
    assert [len(o) for o in obs] == [20, 20]
    assert [h["steps"] for h in agent.history] == [40, 40]
    assert [h["rollout/episode_decisions"] for h in agent.history] == [20, 20]
    assert agent.history[-1]["rollout/env_steps"] == 80
    # each transition is two env steps of the raw env from its start state
    env = gymnasium.make("Pendulum-v1")
    env.reset(seed=agent.seeds.episode_seed(1))
    for t in range(3):
        for _ in range(2):
            o, *_ = env.step(act[1][t].astype(np.float32))
        assert np.allclose(nxt[1][t], o, atol=1e-6) and np.allclose(obs[1][t + 1], o)
    # the evaluation equals a hand-written loop on the raw env, a decision every 2 steps
    returns = []
    for i in range(2):
        env = gymnasium.make("Pendulum-v1")
        o, _ = env.reset(seed=10_000 + i)
        state, total = None, 0.0
        for t in range(40):
            if t % 2 == 0:
                a, state = agent.predict(o, state, episode_start=t == 0)
            o, r, *_ = env.step(a)
            total += float(r)
        returns.append(total)
    assert agent.history[-1]["eval/mean_return"] == pytest.approx(np.mean(returns), rel=1e-9)


def test_config_errors():
    with pytest.raises(ValueError, match="action_repeat must be an integer >= 1"):
        tiny(action_repeat=0)
    with pytest.raises(ValueError, match="must be a multiple of action_repeat"):
        tiny(max_episode_steps=41)
    with pytest.raises(ValueError, match="needs the learned reward"):
        resolve_config(tiny(reward="known"), get_task("Pendulum-v1"))
    with pytest.raises(ValueError, match="needs the learned reward"):
        BayesPolicySearchAgent(
            "Pendulum-v1", tiny(reward="auto"), reward_fn=lambda s, a, s2: a[..., 0]
        )


def test_a_loaded_agent_holds_its_actions_too(tmp_path):
    agent = BayesPolicySearchAgent("Pendulum-v1", tiny(eval_episodes=0), seed=1).learn()
    agent.save(tmp_path / "agent.pt")
    loaded = BayesPolicySearchAgent.load(tmp_path / "agent.pt")
    assert loaded.config.action_repeat == 2 and isinstance(loaded.env, ActionRepeat)
    a = run_episode(agent.env, agent, seed=5, max_steps=10)
    b = run_episode(loaded.env, loaded, seed=5, max_steps=10)
    assert (a.steps, a.env_steps) == (b.steps, b.env_steps) == (10, 20)
    assert a.total_return == b.total_return


def _world_after(episode_steps):
    """A k = 2 Pendulum agent's world after its two episodes and one more made-up episode of
    three transitions whose env steps are ``episode_steps``; refitted."""
    agent = BayesPolicySearchAgent("Pendulum-v1", tiny(eval_episodes=0), seed=3).learn()
    g = np.random.RandomState(0)
    obs, act = g.uniform(-1, 1, (3, 3)), g.uniform(-2, 2, (3, 1))
    nxt, rew = obs + 0.3, np.array([-1.0, -2.0, -9.0])
    steps = None if episode_steps is None else np.array(episode_steps)
    agent.world.add_episode(Episode(float(rew.sum()), 3, obs, act, rew, nxt, True, None, steps))
    agent.world.fit()
    return agent.world


def test_a_short_last_transition_is_left_out_of_the_fits():
    """A transition of fewer env steps than the repeat (the env ended inside a held action)
    is fitted as if it were not there: the same posteriors as a world that never saw it."""
    short, full, unknown = _world_after([2, 2, 1]), _world_after([2, 2, 2]), _world_after(None)
    # without it: the same world, with the made-up episode cut before its last transition
    agent = BayesPolicySearchAgent("Pendulum-v1", tiny(eval_episodes=0), seed=3).learn()
    g = np.random.RandomState(0)
    obs, act = g.uniform(-1, 1, (3, 3)), g.uniform(-2, 2, (3, 1))
    nxt, rew = obs + 0.3, np.array([-1.0, -2.0, -9.0])
    agent.world.add_episode(Episode(-3.0, 2, obs[:2], act[:2], rew[:2], nxt[:2], False))
    agent.world.fit()
    without = agent.world
    x = torch.as_tensor(np.concatenate([obs, act], -1))

    def predictions(world):
        xr = world.reward_input(x, torch.as_tensor(nxt))
        return (*world.dynamics.predict(x), *world.reward_model.predict(xr))

    for a, b in zip(predictions(short), predictions(without)):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert short.full_steps().tolist()[-3:] == [True, True, False]
    # the full one (and one of unknown length, taken as full) is fitted: other posteriors
    assert not torch.equal(predictions(full)[2], predictions(without)[2])
    for a, b in zip(predictions(full), predictions(unknown)):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_a_loaded_agent_logs_on_from_its_env_steps(tmp_path):
    """The reopened logger drops the events past the checkpoint on the env-steps axis: past
    its env steps (80), not its stored transitions (40)."""
    from tensorboard.backend.event_processing import event_accumulator as ea

    config = tiny(eval_episodes=0, episodes=3)
    agent = BayesPolicySearchAgent("Pendulum-v1", config, seed=1, tensorboard_log=tmp_path / "tb")
    agent.learn(2)
    agent.save(tmp_path / "agent.pt")
    agent.logger.close()
    loaded = BayesPolicySearchAgent.load(tmp_path / "agent.pt", tensorboard_log=tmp_path / "tb")
    loaded.learn()
    loaded.logger.close()
    acc = ea.EventAccumulator(str(tmp_path / "tb" / "env_steps"))
    acc.Reload()
    steps = [e.step for e in acc.Scalars("rollout/episode_return_by_env_steps")]
    assert steps == [40, 80, 120]


def test_step_env_steps_of_another_length_is_refused_before_anything_is_stored():
    agent = BayesPolicySearchAgent("Pendulum-v1", tiny(eval_episodes=0), seed=3).learn(1)
    obs = np.zeros((3, 3))
    ep = Episode(0.0, 3, obs, np.zeros((3, 1)), np.zeros(3), obs, False, None, np.array([2, 2]))
    with pytest.raises(ValueError, match="step_env_steps has 2 entries for 3 steps"):
        agent.world.add_episode(ep)
    assert agent.world.num_episodes == 1 and len(agent.world.step_env_steps) == 1
