"""Bad values at the public entry points: one-line errors naming the culprit, by type and not
by truthiness; or, where the request is valid, exactly what was asked."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from agents import BayesPolicySearchAgent, DDPGAgent, PILCOAgent
from agents.ddpg import DDPGConfig
from bayes_policy_search import BPSConfig, CMAESConfig, RewardPrior, thesis_config
from bayes_policy_search.resources import rollout_bytes
from bayes_policy_search.tasks import resolve_episode_horizon
from tests.test_agent import PointMass, tiny


def one_line(exc: pytest.ExceptionInfo) -> str:
    text = str(exc.value)
    assert "\n" not in text, text
    return text


CONFIG_CASES = [
    ({"shared_covariance": "no"}, "shared_covariance must be True or False"),
    ({"belief_tracking": "False"}, "belief_tracking must be True or False"),
    ({"features": True}, "features must be an integer"),
    ({"episodes": True}, "episodes must be an integer"),
    ({"max_episode_steps": 2.5}, "max_episode_steps must be an integer"),
    ({"gamma": "0.9"}, "gamma must be a real number"),
    ({"gamma": float("nan")}, "gamma must be finite"),
    ({"horizon": 0}, "horizon must be an integer >= 1"),
    ({"reward": "magic"}, "reward must be one of"),
    ({"hidden": (8, 0)}, "hidden must be non-empty positive"),
    ({"cmaes": {"popsize": 2.0}}, "popsize must be an integer"),
    ({"reward_prior": {"prior_std": -1.0}}, "reward_prior.prior_std must be > 0"),
]


@pytest.mark.parametrize(("overrides", "fragment"), CONFIG_CASES)
def test_config_values_are_checked_by_type(overrides, fragment):
    with pytest.raises(ValueError, match=fragment.replace("(", r"\(")) as exc:
        thesis_config("Pendulum-v1", **overrides)
    one_line(exc)


def test_numpy_integers_are_welcome_and_normalised():
    config = thesis_config("Pendulum-v1", horizon=np.int64(5), particles=np.int32(3))
    assert config.horizon == 5 and type(config.horizon) is int
    assert CMAESConfig(popsize=np.int64(4)).popsize == 4
    assert RewardPrior(lengthscale=2).lengthscale == 2.0


@pytest.mark.parametrize(
    ("call", "fragment"),
    [
        (lambda: BayesPolicySearchAgent("Pendulum-v1", tiny(), seed=1.9), "seed must be an int"),
        (lambda: BayesPolicySearchAgent("Pendulum-v1", tiny(), seed=-1), "seed must be an int"),
        (lambda: BayesPolicySearchAgent("Pendulum-v1", tiny()).learn(2.7), "episodes must be"),
        (lambda: BayesPolicySearchAgent("Pendulum-v1", tiny(), device="nonsense"), "device"),
        (lambda: BayesPolicySearchAgent("Pendulum-v1", tiny(), device="meta"), "not supported"),
        (lambda: DDPGAgent("Pendulum-v1", device="nonsense"), "unknown device"),
        (lambda: DDPGAgent("Pendulum-v1").learn(episodes=2.5), "episodes must be an integer"),
        (lambda: DDPGConfig(batch_size=True), "batch_size must be an integer"),
        (lambda: PILCOAgent("Pendulum-v1", device="meta"), "not supported"),
        (lambda: BayesPolicySearchAgent("CarRacing-v3", None), "not installed|Box"),
    ],
)
def test_agent_arguments(call, fragment):
    with pytest.raises((ValueError, ImportError), match=fragment) as exc:
        call()
    one_line(exc)


@pytest.mark.skipif(torch.cuda.is_available(), reason="CUDA is here")
def test_a_device_that_is_not_here():
    with pytest.raises(ValueError, match="CUDA is not available") as exc:
        BayesPolicySearchAgent("Pendulum-v1", tiny(), device="cuda")
    one_line(exc)
    with pytest.raises(ValueError, match="CUDA is not available"):
        DDPGAgent("Pendulum-v1", device="cuda")


def test_seeds_of_any_size():
    for seed in (4294967294, 2**64):
        agent = BayesPolicySearchAgent("Pendulum-v1", tiny(), seed=seed)
        assert agent.seed == seed


@pytest.mark.parametrize(
    ("obs", "fragment"),
    [
        (np.array([np.nan, 0.0, 0.0]), "NaN or inf"),
        (np.array([0.0, np.inf, 0.0]), "NaN or inf"),
        (np.zeros((2, 2, 3)), r"observation must be \(S=3,\) or \(n, S\)"),
        (np.zeros(4), r"observation must be \(S=3,\)"),
        ("x", "observation must be numeric"),
    ],
)
def test_predict_checks_its_input(obs, fragment):
    agent = BayesPolicySearchAgent("Pendulum-v1", tiny(eval_episodes=0)).learn()
    with pytest.raises(ValueError, match=fragment) as exc:
        agent.predict(obs)
    one_line(exc)


def test_a_nan_action_never_reaches_the_belief():
    """The belief predict carries is updated only with checked observations and actions: a
    policy that turns NaN is named, and the state keeps its last finite transition."""
    agent = BayesPolicySearchAgent("Pendulum-v1", tiny(eval_episodes=0)).learn()
    obs = np.array([1.0, 0.0, 0.0])
    _, state = agent.predict(obs)
    prev = [t.clone() for t in state.prev]
    theta = agent.policy.get_flat()
    agent.policy.set_flat(theta * np.nan)
    with pytest.raises(ValueError, match="the policy returned a non-finite action") as exc:
        agent.predict(obs, state)
    one_line(exc)
    assert all(torch.equal(a, b) for a, b in zip(state.prev, prev))
    agent.policy.set_flat(theta)
    action, state = agent.predict(obs, state)
    assert np.isfinite(action).all() and torch.isfinite(agent.world.embed(state.beliefs)).all()


def _reward(s, a, s_next):
    return -(s[..., 0] ** 2)


@pytest.mark.parametrize(
    ("kwargs", "fragment"),
    [
        ({"reward_fn": lambda s, a, s2: s.sum()}, r"reward_fn must return shape \(\.\.\.,\)"),
        ({"reward_fn": lambda s, a, s2: s[..., 0] * np.nan}, "non-finite rewards"),
        ({"reward_fn": lambda s: s}, "reward_fn.*failed"),
        ({"reward_fn": 3.0}, "reward_fn must be callable"),
        ({"terminal_fn": lambda s, a, s2: s}, r"terminal_fn must return shape"),
        ({"start_state_fn": lambda P, g: torch.zeros(P, 5)}, r"start_state_fn"),
    ],
)
def test_user_functions_are_checked_before_any_work(kwargs, fragment):
    with pytest.raises(ValueError, match=fragment) as exc:
        BayesPolicySearchAgent(PointMass(), tiny("PointMass"), **kwargs)
    one_line(exc)


class _WideOutput(nn.Module):
    def __init__(self):
        super().__init__()
        self.lin = nn.Linear(4, 2)

    def forward(self, s, e=None):
        return self.lin(torch.cat([s, e], -1))


class _NaNAfterSearchStarts(nn.Module):
    """Fine for the construction-time checks, NaN once the search runs."""

    def __init__(self):
        super().__init__()
        self.lin = nn.Linear(4, 1)
        self.calls = 0

    def forward(self, s, e=None):
        self.calls += 1
        out = self.lin(torch.cat([s, e], -1))
        return out * torch.nan if self.calls > 3 else out


class _Huge(nn.Module):
    def __init__(self):
        super().__init__()
        self.b = nn.Parameter(torch.tensor([1e9], dtype=torch.float64))

    def forward(self, s, e=None):
        return self.b.expand(*s.shape[:-1], 1)


def test_policy_outputs_are_checked():
    with pytest.raises(ValueError, match=r"returned actions of shape .*expected") as exc:
        BayesPolicySearchAgent(PointMass(), tiny("PointMass"), policy=_WideOutput().double())
    one_line(exc)
    # actions of 1e9 are clipped to the action box, in imagination and in the env
    agent = BayesPolicySearchAgent(PointMass(), tiny("PointMass"), policy=_Huge())
    action, _ = agent.predict(np.zeros(2))
    assert action.tolist() == [1.0]


def test_nan_from_the_users_functions_names_them():
    def reward(s, a, s_next):  # finite on the check's small inputs, NaN far out
        return torch.where(s[..., 1].abs() > 1e6, torch.nan, -(s[..., 0] ** 2))

    agent = BayesPolicySearchAgent(
        PointMass(), tiny("PointMass", eval_episodes=0), reward_fn=_reward,
        policy=_NaNAfterSearchStarts().double(),
    )  # fmt: skip
    with pytest.raises(ValueError, match="the policy returned non-finite actions"):
        agent.learn()
    engine = BayesPolicySearchAgent(PointMass(), tiny("PointMass"), reward_fn=reward)
    engine.learn(1)
    engine.world.fit()
    eng = engine.world.rollout_engine(engine.policy, 3, engine.device)
    s0 = torch.tensor([[0.0, 1e7]], dtype=torch.float64)
    with pytest.raises(ValueError, match="reward_fn returned nan at imagined step 0"):
        eng.evaluate(engine.policy.get_flat()[None], s0, eng.draw_noise(1, torch.Generator()))


def test_sizes_that_cannot_fit_are_refused_up_front():
    with pytest.raises(ValueError, match=r"GiB.*reduce one of them") as exc:
        BayesPolicySearchAgent("Pendulum-v1", thesis_config("Pendulum-v1", horizon=10**9))
    one_line(exc)

    def pendulum(**kw):  # the check over Pendulum-v1's 200 steps, as the agent resolves it
        return resolve_episode_horizon(thesis_config("Pendulum-v1", **kw), 200)

    small = rollout_bytes(pendulum(), 3)
    assert small < 2**30  # the thesis settings fit comfortably
    assert rollout_bytes(pendulum(eval_particles=400), 3) > small
    # the linear features widen every history row by the model's inputs: S + A = 4 of D = 50
    linear = rollout_bytes(pendulum(linear_features=True), 3)
    assert small < linear < small * 54 / 50 + 1
    with pytest.raises(ValueError, match="resolve 'episode'"):
        rollout_bytes(thesis_config("Pendulum-v1"), 3)


def test_ddpg_refuses_nan_observations_while_training():
    class NaNObs(PointMass):
        def step(self, action):
            obs, r, term, trunc, info = super().step(action)
            return obs * np.nan, r, term, trunc, info

    tiny_ddpg = DDPGConfig(n_timesteps=50, learning_starts=10, batch_size=8, net_arch=(8,))
    agent = DDPGAgent(NaNObs(), tiny_ddpg, eval_env=PointMass())
    with pytest.raises(ValueError, match="non-finite observation at step 1"):
        agent.learn(episodes=1)


def test_bpsconfig_without_env_accepts_any_env():
    assert BPSConfig().env_id is None


def test_unknown_ids_and_ignored_arguments_are_errors():
    with pytest.raises(ValueError, match=r"Unknown environment id 'Pendulum-v2'.*Pendulum-v1"):
        thesis_config("Pendulum-v2")
    with pytest.raises(ValueError, match="tensorboard_figures=True needs tensorboard_log"):
        BayesPolicySearchAgent("Pendulum-v1", tiny(), tensorboard_figures=True)
