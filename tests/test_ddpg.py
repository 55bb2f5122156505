from __future__ import annotations

import tempfile

import numpy as np
import pytest
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.vec_env import DummyVecEnv

from agents import BayesPolicySearchAgent
from agents.ddpg import DDPGAgent, DDPGConfig
from bayes_policy_search.envs import make_env
from bayes_policy_search.evaluation import evaluate, run_episode
from tests.test_agent import tiny

TINY = DDPGConfig(
    n_timesteps=300,
    learning_starts=50,
    batch_size=32,
    net_arch=(16,),
    eval_every=1,
    eval_episodes=1,
)


def test_ddpg_learn_predict_save_load_round_trip(tmp_path):
    agent = DDPGAgent("Pendulum-v1", TINY, seed=0).learn(episodes=2)
    assert agent.num_episodes == 2 and agent.env_steps == 400
    assert all("eval/mean_return" in h for h in agent.history)
    obs = np.zeros((5, 3), dtype=np.float32) + 0.2
    agent.save(tmp_path / "ddpg")
    loaded = DDPGAgent.load(tmp_path / "ddpg", config=TINY)
    assert np.array_equal(agent.predict(obs)[0], loaded.predict(obs)[0])
    assert loaded.num_episodes == 2


def test_ddpg_learn_writes_no_folder_of_its_own(tmp_path, monkeypatch):
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))  # SB3's default logger's home
    monkeypatch.delenv("SB3_LOGDIR", raising=False)
    DDPGAgent("Pendulum-v1", TINY, seed=0).learn(episodes=1)
    assert list(tmp_path.glob("SB3-*")) == []  # (torch may cache its own things there)


def test_ddpg_load_asks_again_for_an_env_object_an_id_would_not_rebuild(tmp_path):
    import gymnasium

    g5 = gymnasium.make("Pendulum-v1", g=5.0)
    DDPGAgent(g5, TINY, seed=0, eval_env=gymnasium.make("Pendulum-v1", g=5.0)).save(tmp_path / "d")
    with pytest.raises(ValueError, match=r"pass env= \(Pendulum-v1 with kwargs \{'g': 5.0\}\)"):
        DDPGAgent.load(tmp_path / "d", config=TINY)  # not quietly on Pendulum-v1's own g = 10
    loaded = DDPGAgent.load(tmp_path / "d", gymnasium.make("Pendulum-v1", g=5.0), config=TINY)
    assert loaded.env.unwrapped.g == 5.0


def test_ddpg_same_seed_identical():
    a = DDPGAgent("Pendulum-v1", TINY, seed=4).learn(episodes=2)
    b = DDPGAgent("Pendulum-v1", TINY, seed=4).learn(episodes=2)
    assert [h["return"] for h in a.history] == [h["return"] for h in b.history]


@pytest.mark.parametrize("which", ["ddpg", "bps"])
def test_sb3_evaluate_policy_equals_our_harness(which):
    if which == "ddpg":
        agent = DDPGAgent("Pendulum-v1", TINY, seed=0).learn(episodes=1)
    else:  # belief input on (the default): the belief travels in predict's state
        agent = BayesPolicySearchAgent(
            "Pendulum-v1", tiny(eval_episodes=0, max_episode_steps=None)
        ).learn()
        assert agent.world.embedding is not None
    seeds = [10_000, 10_001]
    sb3 = []
    for seed in seeds:
        vec = DummyVecEnv([lambda: make_env("Pendulum-v1")])
        vec.seed(seed)
        sb3.append(evaluate_policy(agent, vec, n_eval_episodes=1)[0])
        ours = run_episode(make_env("Pendulum-v1"), agent, seed=seed).total_return
        # SB3's VecEnv sums the rewards in float32
        assert sb3[-1] == pytest.approx(ours, rel=1e-5, abs=1e-4)
    # and the lockstep harness the agents use after every episode scores the same
    envs = [make_env("Pendulum-v1") for _ in seeds]
    lockstep = evaluate(agent, envs[0], seeds=seeds, envs=envs).returns
    np.testing.assert_allclose(lockstep, sb3, rtol=1e-5, atol=1e-4)


def test_ddpg_never_evaluates_on_its_training_env():
    env = make_env("Pendulum-v1")
    agent = DDPGAgent(env, TINY, seed=0)
    assert agent.env is env and agent.eval_env.unwrapped is not env.unwrapped
    agent.learn(episodes=3)  # an evaluation after every episode (eval_every=1)
    assert [h["steps"] for h in agent.history] == [200, 200, 200]
    assert agent.evaluate().mean == agent.history[-1]["eval/mean_return"]  # on demand, the same
    with pytest.raises(ValueError, match="separate"):
        DDPGAgent(env, TINY, eval_env=env)


def test_ddpg_save_load_any_file_name(tmp_path):
    agent = DDPGAgent("Pendulum-v1", TINY, seed=0)
    agent.save(tmp_path / "x.pt")
    assert (tmp_path / "x.pt").is_file()
    loaded = DDPGAgent.load(tmp_path / "x.pt", config=TINY)
    obs = np.zeros((2, 3), dtype=np.float32)
    assert np.array_equal(agent.predict(obs)[0], loaded.predict(obs)[0])


def test_ddpg_bad_input():
    with pytest.raises(ValueError, match="noise_type"):
        DDPGConfig(noise_type="gaussian")
    with pytest.raises(ValueError, match="Box"):
        DDPGAgent("CartPole-v1")
    with pytest.raises(ValueError, match="episodes"):
        DDPGAgent("Pendulum-v1", TINY).learn(episodes=0)


@pytest.mark.parametrize(
    ("meta", "zip_bytes", "message"),
    [
        ('{"env_id": "Pendulum-v1", "se', None, r"ddpg\.meta\.json is corrupt \(not JSON"),
        ("[1, 2]", None, r"ddpg\.meta\.json is corrupt \(not a JSON object\)"),
        ('{"env_id": "Pendulum-v1"}', None, r"ddpg\.meta\.json is corrupt \(no int 'seed'\)"),
        (None, b"not a zip", r"ddpg is not a readable SB3 DDPG checkpoint"),
    ],
)
def test_ddpg_load_of_a_corrupt_checkpoint_is_a_one_line_error(tmp_path, meta, zip_bytes, message):
    DDPGAgent("Pendulum-v1", TINY, seed=0).save(tmp_path / "ddpg")
    if meta is not None:
        (tmp_path / "ddpg.meta.json").write_text(meta)
    if zip_bytes is not None:
        (tmp_path / "ddpg").write_bytes(zip_bytes)
    with pytest.raises(ValueError, match=message):
        DDPGAgent.load(tmp_path / "ddpg", config=TINY)


def test_ddpg_load_refuses_a_seed_of_its_own(tmp_path):
    DDPGAgent("Pendulum-v1", TINY, seed=0).save(tmp_path / "ddpg")
    with pytest.raises(ValueError, match="keeps the seed it was trained with"):
        DDPGAgent.load(tmp_path / "ddpg", config=TINY, seed=3)


def test_ddpg_keeps_the_sb3_tensorboard_log_its_config_asks_for(tmp_path):
    config = DDPGConfig(**{**TINY.__dict__, "extra": {"tensorboard_log": str(tmp_path)}})
    DDPGAgent("Pendulum-v1", config, seed=0).learn(episodes=1)
    assert any(tmp_path.rglob("events.out.tfevents.*"))
