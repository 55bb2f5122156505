from __future__ import annotations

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


def test_compare_script_tiny_budget_writes_csv_png_and_resumes(tmp_path, monkeypatch):
    import csv
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    # a tiny DDPG budget through the CLI: 1 episode per seed with the zoo config is 200 steps
    cmd = [
        sys.executable,
        str(root / "scripts" / "compare.py"),
        "--env",
        "Pendulum-v1",
        "--agents",
        "ddpg",
        "--seeds",
        "0",
        "1",
        "--episodes",
        "1",
        "--workers",
        "2",
        "--out",
        str(tmp_path / "cmp"),
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    with (tmp_path / "cmp" / "runs.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert set(rows[0]) == {
        "agent",
        "seed",
        "episode",
        "env_steps",
        "return",
        "eval_mean_return",
        "wall_s",
    }
    assert {(r["agent"], r["seed"]) for r in rows} == {("ddpg", "0"), ("ddpg", "1")}
    from PIL import Image

    with Image.open(tmp_path / "cmp" / "returns.png") as im:
        assert im.size[0] > 100
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert again.returncode == 0 and "finished" not in again.stdout


def test_compare_script_bad_input(tmp_path):
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    base = [sys.executable, str(root / "scripts" / "compare.py")]
    (tmp_path / "file").write_text("x")
    for extra, msg in [
        (["--agents", "sac"], "unknown agent"),
        (["--seeds"], "seeds"),
        (["--episodes", "0"], ">= 1"),
        (["--out", str(tmp_path / "file")], "not a directory"),
    ]:
        args = ["--out", str(tmp_path / "o")] if "--out" not in extra else []
        proc = subprocess.run(base + extra + args, capture_output=True, text=True, timeout=60)
        assert proc.returncode != 0 and msg in proc.stderr, (extra, proc.stderr)


def test_compare_script_reports_a_crashed_worker(tmp_path):
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    cmd = [
        sys.executable,
        str(root / "scripts" / "compare.py"),
        "--env",
        "Pendulum-v9",
        "--agents",
        "ddpg",
        "--seeds",
        "3",
        "--episodes",
        "1",
        "--workers",
        "1",
        "--out",
        str(tmp_path / "cmp"),
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 1
    assert "FAILED (ddpg, seed 3)" in proc.stderr and "Pendulum-v1" in proc.stderr
    assert (tmp_path / "cmp" / "runs.csv").read_text().startswith("agent,seed")
