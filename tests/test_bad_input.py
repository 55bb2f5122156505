"""A table-driven sweep of bad inputs across the public API and the CLI: each must raise the
stated error type with a message that names the problem."""

from __future__ import annotations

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
from bayes_policy_search.evaluation import run_episode
from bayes_policy_search.models import BLRRegressor, RandomFourierFeatures
from bayes_policy_search.optim.cmaes import CMAESConfig
from bayes_policy_search.policy import MLPPolicy
from tests.test_agent import PointMass, tiny

ROOT = Path(__file__).resolve().parents[1]
f64 = torch.float64


class NaNRewardEnv(PointMass):
    def step(self, action):
        obs, _, term, trunc, info = super().step(action)
        return obs, float("nan"), term, trunc, info


def _agent():
    return BayesPolicySearchAgent("Pendulum-v1", tiny())


def _fit(x, y):
    BLRRegressor(2, 1, 4).fit(x, y)


CASES = [
    # (id, callable, error type, message fragment)
    ("unknown env id", lambda: BayesPolicySearchAgent("Pendulum-v7"), ValueError, "Pendulum-v1"),
    ("discrete actions", lambda: BayesPolicySearchAgent("CartPole-v1"), ValueError, "Box"),
    ("horizon 0", lambda: thesis_config("Pendulum-v1", horizon=0), ValueError, "horizon"),
    ("particles 0", lambda: thesis_config("Pendulum-v1", particles=0), ValueError, "particles"),
    ("features 0", lambda: thesis_config("Pendulum-v1", features=0), ValueError, "features"),
    (
        "reward features 0",
        lambda: thesis_config("Pendulum-v1", reward_features=0),
        ValueError,
        "reward_features",
    ),
    ("episodes 0", lambda: thesis_config("Pendulum-v1", episodes=0), ValueError, "episodes"),
    ("gamma 0", lambda: thesis_config("Pendulum-v1", gamma=0.0), ValueError, "gamma"),
    ("reward kind", lambda: thesis_config("Pendulum-v1", reward="oracle"), ValueError, "reward"),
    (
        "linear reward features with a hand-set reward prior",
        lambda: thesis_config("Pendulum-v1", reward_linear_features=True, reward_prior={}),
        ValueError,
        "reward_linear_features needs an LML-fitted reward model",
    ),
    (
        "a zero reward prior mean with a hand-set reward prior",
        lambda: thesis_config("Pendulum-v1", reward_prior_mean="zero", reward_prior={}),
        ValueError,
        "reward_prior_mean='zero' is a setting of the LML-fitted reward model",
    ),
    (
        "incumbent tolerance 1",
        lambda: thesis_config("Pendulum-v1", incumbent_tolerance=1.0),
        ValueError,
        "incumbent_tolerance must be in",
    ),
    (
        "centred raw targets",
        lambda: BLRRegressor(2, 1, 5, normalize_targets=False, center_targets=True),
        ValueError,
        "center_targets=True needs normalize_targets=True",
    ),
    (
        "linear_std 0",
        lambda: BLRRegressor(2, 1, 5, linear=True, linear_std=0.0),
        ValueError,
        "linear_std",
    ),
    (
        "reward inputs",
        lambda: thesis_config("Pendulum-v1", reward_inputs="s"),
        ValueError,
        "reward_inputs",
    ),
    (
        "rollout dtype",
        lambda: thesis_config("Pendulum-v1", rollout_dtype="float16"),
        ValueError,
        "rollout_dtype",
    ),
    ("belief dim 0", lambda: thesis_config("Pendulum-v1", belief_dim=0), ValueError, "belief_dim"),
    ("no hidden layer", lambda: thesis_config("Pendulum-v1", hidden=()), ValueError, "hidden"),
    (
        "random > total episodes",
        lambda: thesis_config("Pendulum-v1", episodes=1, random_episodes=2),
        ValueError,
        "random_episodes",
    ),
    ("popsize 1", lambda: CMAESConfig(popsize=1), ValueError, "popsize"),
    ("sigma0 < 0", lambda: CMAESConfig(sigma0=-1.0), ValueError, "sigma0"),
    ("generations 0", lambda: CMAESConfig(generations=0), ValueError, "generations"),
    ("unknown config field", lambda: BPSConfig.from_dict({"horizonn": 3}), ValueError, "horizonn"),
    ("observation shape", lambda: _agent().predict(np.zeros(5)), ValueError, "S=3"),
    ("NaN observation", lambda: _agent().predict(np.array([math.nan, 0, 0])), ValueError, "NaN"),
    (
        "NaN targets",
        lambda: _fit(torch.zeros(4, 2, dtype=f64), torch.full((4, 1), math.nan, dtype=f64)),
        ValueError,
        "non-finite",
    ),
    (
        "target shape",
        lambda: _fit(torch.zeros(4, 2, dtype=f64), torch.zeros(3, 1, dtype=f64)),
        ValueError,
        "N=4",
    ),
    (
        "zero data",
        lambda: _fit(torch.zeros(0, 2, dtype=f64), torch.zeros(0, 1, dtype=f64)),
        ValueError,
        "N = 0",
    ),
    ("D < 1", lambda: RandomFourierFeatures(2, 0), ValueError, "num_features"),
    (
        "negative lengthscale",
        lambda: RandomFourierFeatures(2, 3, lengthscale=-1.0),
        ValueError,
        "lengthscale",
    ),
    (
        "known reward, none known",
        lambda: BayesPolicySearchAgent(PointMass(), tiny("PointMass", reward="known")),
        ValueError,
        "reward_fn",
    ),
    (
        "policy of the wrong shape",
        lambda: BayesPolicySearchAgent(
            "Pendulum-v1", tiny(), policy=MLPPolicy(5, 1, [-2.0], [2.0], belief_dim=3)
        ),
        ValueError,
        "state_dim",
    ),
    (
        "NaN reward from env",
        lambda: run_episode(NaNRewardEnv(), None, seed=0, random_actions=np.random.RandomState(0)),
        ValueError,
        "reward",
    ),
    ("learn(0)", lambda: _agent().learn(0), ValueError, "episodes"),
    (
        "missing checkpoint",
        lambda: BayesPolicySearchAgent.load("/nonexistent/agent.pt"),
        FileNotFoundError,
        "no checkpoint",
    ),
]


@pytest.mark.parametrize(
    ("fn", "exc", "fragment"), [c[1:] for c in CASES], ids=[c[0] for c in CASES]
)
def test_bad_input(fn, exc, fragment):
    with pytest.raises(exc, match=fragment):
        fn()


def test_bad_files(tmp_path):
    bad = tmp_path / "x.pt"
    bad.write_bytes(b"\x00" * 50)
    with pytest.raises(ValueError, match="not a bayes-policy-search checkpoint"):
        BayesPolicySearchAgent.load(bad)
    torch.save({"format": "something-else"}, bad)
    with pytest.raises(ValueError, match="not a bayes-policy-search"):
        BayesPolicySearchAgent.load(bad)
    with pytest.raises(ValueError, match="cannot resume"):
        BayesPolicySearchAgent.resume(tmp_path / "empty")


@pytest.mark.parametrize(
    ("args", "fragment"),
    [
        (["--env", "Pendulum-v7"], "Pendulum-v1"),
        (["--threads", "0"], "threads"),
        (["--horizon", "0"], "horizon"),
        (["--env", "CartPole-v1"], "Box"),
        (["--resume", "/nonexistent/run"], "cannot resume"),
    ],
)
def test_cli_bad_input(tmp_path, args, fragment):
    logdir = [] if "--resume" in args else ["--logdir", str(tmp_path)]  # --resume refuses it
    cmd = [sys.executable, str(ROOT / "scripts" / "train.py"), *logdir, "--quiet", *args]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0 and fragment in proc.stderr, proc.stderr
    assert not any(tmp_path.iterdir())  # nothing half-written


def test_gymnasium_env_without_bounds():
    class Unbounded(PointMass):
        action_space = gymnasium.spaces.Box(-np.inf, np.inf, (1,), np.float32)

    with pytest.raises(ValueError, match="unbounded"):
        BayesPolicySearchAgent(Unbounded(), tiny("PointMass"))
