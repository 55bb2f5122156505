"""Env specs against the real envs: rewards, reset distributions, checks, shaping wrapper."""

from __future__ import annotations

import math
import types
import warnings
from collections.abc import Callable, Iterator

import gymnasium
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

from bayes_policy_search.envs import ShapedRewardWrapper, check_env_spaces, make_env
from bayes_policy_search.tasks import Task, get_task

THESIS_DIMS = {
    "Pendulum-v1": (3, 1),
    "MountainCarContinuous-v0": (2, 1),
    "InvertedPendulumBulletEnv-v0": (5, 1),
    "InvertedDoublePendulumBulletEnv-v0": (9, 1),
}
N_TRANSITIONS = 300


@pytest.fixture
def env_factory() -> Iterator[Callable[..., gymnasium.Env]]:
    """make_env that closes what it made (pybullet envs hold a physics client)."""
    made: list[gymnasium.Env] = []

    def factory(env_id: str, **kwargs: object) -> gymnasium.Env:
        env = make_env(env_id, **kwargs)
        made.append(env)
        return env

    yield factory
    for env in made:
        env.close()


def _t(x: np.ndarray | list[float]) -> torch.Tensor:
    return torch.as_tensor(np.asarray(x, dtype=np.float64))


def _reward(env_id: str, s: np.ndarray, a: np.ndarray, s_next: np.ndarray) -> np.ndarray:
    """The spec's reward_fn on stacked float64 transitions."""
    reward_fn = get_task(env_id).reward_fn
    assert reward_fn is not None
    return reward_fn(_t(s), _t(a), _t(s_next)).numpy()


def _wrap_angle(x: np.ndarray) -> np.ndarray:
    return (x + np.pi) % (2 * np.pi) - np.pi


# --------------------------------------------------------------------------------------------
# reward functions against env.step


def test_pendulum_reward_matches_env(env_factory: Callable[..., gymnasium.Env]) -> None:
    env = env_factory("Pendulum-v1")
    raw = env.unwrapped
    rng = np.random.default_rng(0)
    obs, _ = env.reset(seed=0)
    rows: dict[str, list] = {k: [] for k in ("s_exact", "s_obs", "a", "s_next", "r", "f32")}
    for t in range(N_TRANSITIONS):
        if t % 10 == 0:  # unnormalised angles and the full speed range too
            raw.state = np.array([rng.uniform(-12.0, 12.0), rng.uniform(-8.0, 8.0)])
            th, thdot = raw.state
            obs = np.array([np.cos(th), np.sin(th), thdot], dtype=np.float32)
        th, thdot = raw.state
        use_f32 = t % 2 == 0
        a = rng.uniform(-4.0, 4.0, size=1).astype(np.float32 if use_f32 else np.float64)
        obs_next, r, _, truncated, _ = env.step(a)
        rows["s_exact"].append([np.cos(th), np.sin(th), thdot])  # float64 internal state
        rows["s_obs"].append(obs)
        rows["a"].append(a)
        rows["s_next"].append(obs_next)
        rows["r"].append(r)
        rows["f32"].append(use_f32)
        obs = env.reset()[0] if truncated else obs_next
    a = np.array(rows["a"], dtype=np.float64)
    assert np.mean(np.abs(a) > 2.0) > 0.3  # out-of-bounds torques are clipped by the env
    r_env = np.array(rows["r"])
    f32 = np.array(rows["f32"])
    r_exact = _reward("Pendulum-v1", np.array(rows["s_exact"]), a, np.array(rows["s_next"]))
    # float64 actions: the env computes in float64. float32 actions: numpy 2 evaluates the env's
    # 0.001 * u**2 in float32 (u is a float32 scalar), an error of a few 1e-10.
    np.testing.assert_allclose(r_exact[~f32], r_env[~f32], rtol=0, atol=1e-12)
    np.testing.assert_allclose(r_exact[f32], r_env[f32], rtol=0, atol=1e-9)
    # From the float32 observations, the angle and speed carry float32 rounding.
    r_obs = _reward("Pendulum-v1", np.array(rows["s_obs"]), a, np.array(rows["s_next"]))
    np.testing.assert_allclose(r_obs, r_env, rtol=0, atol=1e-5)


def test_mountain_car_reward_matches_env(env_factory: Callable[..., gymnasium.Env]) -> None:
    env = env_factory("MountainCarContinuous-v0")
    raw = env.unwrapped
    rng = np.random.default_rng(1)
    obs, _ = env.reset(seed=1)
    s_list, a_list, sn_list, r_list, term_list = [], [], [], [], []
    for t in range(N_TRANSITIONS):
        if t % 3 == 0:  # near and past the goal, moving either way
            obs = np.array([rng.uniform(0.35, 0.6), rng.uniform(-0.07, 0.07)], dtype=np.float32)
            raw.state = obs.copy()
        dtype = np.float32 if t % 2 == 0 else np.float64
        a = rng.uniform(-2.0, 2.0, size=1).astype(dtype)
        obs_next, r, terminated, truncated, _ = env.step(a)
        s_list.append(obs)
        a_list.append(a)
        sn_list.append(obs_next)
        r_list.append(r)
        term_list.append(terminated)
        obs = env.reset()[0] if terminated or truncated else obs_next
    s, a, s_next = np.array(s_list), np.array(a_list, dtype=np.float64), np.array(sn_list)
    term = np.array(term_list)
    past_goal_backwards = (s_next[:, 0] >= 0.45) & (s_next[:, 1] < 0)
    assert term.sum() >= 20 and (~term).sum() >= 20
    assert past_goal_backwards.sum() >= 5 and not term[past_goal_backwards].any()
    assert np.mean(np.abs(a) > 1.0) > 0.3  # the env penalises the unclipped action
    r_fn = _reward("MountainCarContinuous-v0", s, a, s_next)
    np.testing.assert_allclose(r_fn, np.array(r_list), rtol=0, atol=1e-10)
    terminal = get_task("MountainCarContinuous-v0").terminal_fn
    t_fn = terminal(*(torch.as_tensor(v, dtype=torch.float64) for v in (s, a, s_next)))
    np.testing.assert_array_equal(t_fn.numpy(), term)


def _random_transitions(env, seed, action_high, before=None, after=None):
    """N_TRANSITIONS steps with uniform random actions (reset on episode end): arrays of s, a,
    s_next, r, terminated, and of ``before()`` / ``after()`` probed around each step."""
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    rows = {k: [] for k in ("s", "a", "s_next", "r", "term", "before", "after")}
    for _ in range(N_TRANSITIONS):
        if before is not None:
            rows["before"].append(before(obs))
        a = rng.uniform(-action_high, action_high, size=1).astype(np.float32)
        obs_next, r, terminated, truncated, _ = env.step(a)
        if after is not None:
            rows["after"].append(after())
        for k, v in (("s", obs), ("a", a), ("s_next", obs_next), ("r", r), ("term", terminated)):
            rows[k].append(v)
        obs = env.reset()[0] if terminated or truncated else obs_next
    out = {k: np.array(v, dtype=np.float64) for k, v in rows.items() if k != "term"}
    out["term"] = np.array(rows["term"], dtype=bool)
    return out


def test_inverted_double_pendulum_reward_matches_env(
    env_factory: Callable[..., gymnasium.Env],
) -> None:
    env_id = "InvertedDoublePendulumBulletEnv-v0"
    env = env_factory(env_id)
    robot = env.unwrapped.robot

    def exact_state(obs):  # the simulator's pre-step state, float64
        x, vx = robot.slider.current_position()
        th, thdot = robot.j1.current_position()
        g, gdot = robot.j2.current_position()
        return [x, vx, obs[2], np.cos(th), np.sin(th), thdot, np.cos(g), np.sin(g), gdot]

    d = _random_transitions(env, 2, 2.0, before=exact_state)
    a, s_next, r_env = d["a"], d["s_next"], d["r"]
    r_exact = _reward(env_id, d["before"], a, s_next)
    np.testing.assert_allclose(r_exact, r_env, rtol=0, atol=1e-10)
    r_obs = _reward(env_id, d["s"], a, s_next)
    np.testing.assert_allclose(r_obs, r_env, rtol=0, atol=1e-5)
    assert r_env.std() > 0.1  # the episodes covered more than the upright pose


def test_shaped_inverted_pendulum_reward(env_factory: Callable[..., gymnasium.Env]) -> None:
    env_id = "InvertedPendulumBulletEnv-v0"
    task = get_task(env_id)
    assert task.shaped and task.reward_inputs == "sas"
    env = task.wrap(env_factory(env_id))
    robot = env.unwrapped.robot
    rng = np.random.default_rng(3)
    env.reset(seed=3)
    rewards, cos_theta = [], []
    for _ in range(N_TRANSITIONS):
        a = rng.uniform(-2.0, 2.0, size=1).astype(np.float32)
        obs_next, r, terminated, truncated, info = env.step(a)
        assert info["original_reward"] == 1.0
        assert r == float(obs_next[2])
        rewards.append(r)
        cos_theta.append(math.cos(robot.j1.current_position()[0]))
        if terminated or truncated:
            env.reset()
    np.testing.assert_allclose(rewards, cos_theta, rtol=0, atol=1e-7)
    assert min(rewards) < math.cos(0.2)  # some steps reached the termination angle


# per env: the seed of the random transitions, the simulator value the env tests after each
# step, and where the float32 observation may disagree with the env's float64 test
_TERMINAL_CASES = {
    "InvertedPendulumBulletEnv-v0": (
        4,
        lambda robot: robot.j1.current_position()[0],  # the pole angle
        lambda v: np.abs(np.abs(v) - 0.2) < 1e-6,
    ),
    "InvertedDoublePendulumBulletEnv-v0": (
        5,
        lambda robot: robot.pos_y,  # pole2's centre of mass, from the PRE-step link state
        lambda v: np.abs(v - 0.7) < 1e-5,
    ),
}


@pytest.mark.parametrize("env_id", sorted(_TERMINAL_CASES))
def test_terminal_fn_matches_env(env_factory: Callable[..., gymnasium.Env], env_id: str) -> None:
    seed, probe, near_fn = _TERMINAL_CASES[env_id]
    env = env_factory(env_id)
    robot = env.unwrapped.robot
    d = _random_transitions(env, seed, 1.0, after=lambda: probe(robot))
    term = d["term"]
    assert term.sum() >= 10 and (~term).sum() >= 100
    fn = get_task(env_id).terminal_fn
    t_fn = fn(*(torch.as_tensor(d[k]) for k in ("s", "a", "s_next"))).numpy()
    near = near_fn(d["after"])
    assert (~near).sum() >= 100
    np.testing.assert_array_equal(t_fn[~near], term[~near])


def test_check_env_passes_for_shaped_wrapper(env_factory: Callable[..., gymnasium.Env]) -> None:
    env = get_task("InvertedPendulumBulletEnv-v0").wrap(env_factory("InvertedPendulumBulletEnv-v0"))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env, skip_render_check=True)
    expected = ("different from the unwrapped", "infinity")  # a wrapper; pybullet's inf bounds
    unexpected = [str(w.message) for w in caught if not any(e in str(w.message) for e in expected)]
    assert unexpected == []


def test_shaped_wrapper_errors(env_factory: Callable[..., gymnasium.Env]) -> None:
    env = ShapedRewardWrapper(env_factory("Pendulum-v1"), get_task("Pendulum-v1").reward_fn)
    with pytest.raises(gymnasium.error.ResetNeeded):
        env.step(np.zeros(1, dtype=np.float32))
    with pytest.raises(ValueError, match="reward_fn"):
        ShapedRewardWrapper(gymnasium.make("Acrobot-v1"), None)


@pytest.mark.parametrize("env_id", ["Pendulum-v1", "InvertedDoublePendulumBulletEnv-v0"])
def test_reward_fn_is_batched_and_keeps_dtype(env_id: str) -> None:
    reward_fn = get_task(env_id).reward_fn
    assert reward_fn is not None
    S, A = THESIS_DIMS[env_id]
    gen = torch.Generator().manual_seed(0)
    s = torch.rand(4, 3, S, generator=gen)  # (C, P, S) float32
    a = torch.rand(4, 3, A, generator=gen)
    r = reward_fn(s, a, s)
    assert r.shape == (4, 3) and r.dtype == torch.float32
    r64 = reward_fn(s.double(), a.double(), s.double())
    loop = torch.stack([reward_fn(s[i].double(), a[i].double(), s[i].double()) for i in range(4)])
    torch.testing.assert_close(r64, loop, rtol=0, atol=0)
    with pytest.raises(ValueError, match="shape"):
        reward_fn(s[..., :-1], a, s[..., :-1])


# --------------------------------------------------------------------------------------------
# start states against env.reset


def _pendulum_support(x: np.ndarray) -> np.ndarray:
    return (np.abs(x[:, 0] ** 2 + x[:, 1] ** 2 - 1) < 1e-6) & (np.abs(x[:, 2]) <= 1.0)


def _mountain_car_support(x: np.ndarray) -> np.ndarray:
    return (x[:, 0] >= -0.6) & (x[:, 0] <= -0.4) & (x[:, 1] == 0)


def _single_pole_support(offset: float) -> Callable[[np.ndarray], np.ndarray]:
    def support(x: np.ndarray) -> np.ndarray:
        th = np.arctan2(x[:, 3], x[:, 2])
        at_rest = (x[:, 0] == 0) & (x[:, 1] == 0) & (x[:, 4] == 0)
        return at_rest & (np.abs(_wrap_angle(th - offset)) <= 0.1 + 1e-6)

    return support


def _double_pole_support(x: np.ndarray) -> np.ndarray:
    th, g = np.arctan2(x[:, 4], x[:, 3]), np.arctan2(x[:, 7], x[:, 6])
    pos_x = 0.6 * np.sin(th) + 0.3 * np.sin(th + g)  # pole2's centre of mass, cart at 0
    at_rest = (x[:, 0] == 0) & (x[:, 1] == 0) & (x[:, 5] == 0) & (x[:, 8] == 0)
    angles_ok = (np.abs(th) <= 0.1 + 1e-6) & (np.abs(g) <= 0.1 + 1e-6)
    return at_rest & angles_ok & (np.abs(x[:, 2] - pos_x) < 1e-6)


# (support predicate, column and (low, high) of one uniform coordinate to check coverage)
START_CASES = {
    "Pendulum-v1": (_pendulum_support, 2, (-1.0, 1.0)),
    "MountainCarContinuous-v0": (_mountain_car_support, 0, (-0.6, -0.4)),
    "InvertedPendulumBulletEnv-v0": (_single_pole_support(0.0), 3, (-0.1, 0.1)),
    "InvertedPendulumSwingupBulletEnv-v0": (_single_pole_support(3.1415), 3, (-0.1, 0.1)),
    "InvertedDoublePendulumBulletEnv-v0": (_double_pole_support, 7, (-0.1, 0.1)),
}


@pytest.mark.parametrize("env_id", list(START_CASES))
def test_start_states_lie_in_reset_support(
    env_id: str, env_factory: Callable[..., gymnasium.Env]
) -> None:
    support, col, (low, high) = START_CASES[env_id]
    env = env_factory(env_id)
    start_state_fn = get_task(env_id).start_state_fn
    assert start_state_fn is not None
    S, _ = check_env_spaces(env)

    rng_state = torch.get_rng_state()
    x = start_state_fn(500, torch.Generator().manual_seed(0))
    assert torch.equal(torch.get_rng_state(), rng_state)  # global RNG untouched
    assert x.shape == (500, S) and x.dtype == torch.float64 and x.device.type == "cpu"
    assert torch.equal(x, start_state_fn(500, torch.Generator().manual_seed(0)))
    assert not torch.equal(x, start_state_fn(500, torch.Generator().manual_seed(1)))
    xs = x.numpy()
    assert support(xs).all()
    assert all(env.observation_space.contains(row.astype(np.float32)) for row in xs)
    span = high - low  # the samples fill the support, not a corner of it
    assert xs[:, col].min() < low + 0.05 * span and xs[:, col].max() > high - 0.05 * span

    resets = np.array([env.reset(seed=i)[0] for i in range(30)], dtype=np.float64)
    assert support(resets).all()  # the predicate describes the env's own resets
    assert start_state_fn(0, torch.Generator()).shape == (0, S)


def test_start_state_fn_argument_errors() -> None:
    start_state_fn = get_task("Pendulum-v1").start_state_fn
    assert start_state_fn is not None
    with pytest.raises(ValueError, match="non-negative int"):
        start_state_fn(-1, torch.Generator())
    with pytest.raises(ValueError, match="Generator"):
        start_state_fn(3, None)  # type: ignore[arg-type]


# --------------------------------------------------------------------------------------------
# make_env, check_env_spaces, get_task


@pytest.mark.parametrize("env_id", list(THESIS_DIMS))
def test_make_env_thesis_ids(env_id: str, env_factory: Callable[..., gymnasium.Env]) -> None:
    env = env_factory(env_id)
    assert check_env_spaces(env) == THESIS_DIMS[env_id]
    obs, _ = env.reset(seed=0)
    assert obs.shape == (THESIS_DIMS[env_id][0],)


@pytest.mark.parametrize(
    ("bad_id", "suggestion"),
    [
        ("Pendulum-v2", "'Pendulum-v1'"),
        ("pendulum-v1", "'Pendulum-v1'"),
        ("InvertedPendulumBulletEnv-v1", "'InvertedPendulumBulletEnv-v0'"),
    ],
)
def test_make_env_unknown_id_suggests(bad_id: str, suggestion: str) -> None:
    with pytest.raises(ValueError, match="Unknown environment id") as info:
        make_env(bad_id)
    assert suggestion in str(info.value)
    with pytest.raises(ValueError, match="Unknown environment id"):
        get_task(bad_id)


def test_make_env_rejects_discrete_actions() -> None:
    with pytest.raises(ValueError, match=r"continuous.*Box"):
        make_env("CartPole-v1")


def _fake_env(obs_space: gymnasium.Space, act_space: gymnasium.Space) -> types.SimpleNamespace:
    return types.SimpleNamespace(observation_space=obs_space, action_space=act_space, spec=None)


def test_check_env_spaces_errors() -> None:
    box1 = gymnasium.spaces.Box(-1.0, 1.0, shape=(2,))
    assert check_env_spaces(_fake_env(box1, box1)) == (2, 2)
    cases = [
        (box1, gymnasium.spaces.Discrete(3), r"continuous.*Box"),
        (box1, gymnasium.spaces.Box(-1.0, 1.0, shape=(2, 2)), "1-D action"),
        (box1, gymnasium.spaces.Box(-np.inf, np.inf, shape=(2,)), "unbounded"),
        (box1, gymnasium.spaces.Box(-1, 1, shape=(2,), dtype=np.int64), "float"),
        (gymnasium.spaces.Box(0, 255, shape=(8, 8, 3)), box1, "FlattenObservation"),
        (gymnasium.spaces.Dict({"x": box1}), box1, "FlattenObservation"),
    ]
    for obs_space, act_space, message in cases:
        with pytest.raises(ValueError, match=message):
            check_env_spaces(_fake_env(obs_space, act_space))
    with pytest.raises(ValueError, match="observation_space"):
        check_env_spaces(object())


def test_get_task() -> None:
    for env_id in THESIS_DIMS:
        task = get_task(env_id)
        assert task.env_id == env_id
        assert task.reward_fn is not None and task.start_state_fn is not None
        assert task.shaped == (env_id == "InvertedPendulumBulletEnv-v0")
        assert len(task.target_state) == THESIS_DIMS[env_id][0]
    assert get_task("Pendulum-v1").reward_inputs == "sa"
    assert get_task("MountainCarContinuous-v0").reward_inputs == "sas"
    bare = get_task("Acrobot-v1")
    assert bare.reward_fn is None and bare.terminal_fn is None and bare.settings == {}
    with pytest.raises(ValueError, match="reward_inputs"):
        Task("Pendulum-v1", reward_inputs="s")
    with pytest.raises(ValueError, match="goal_velocity"):
        get_task("MountainCarContinuous-v0", goal_velocity=0.1)


def test_task_make_kwargs_reach_the_env() -> None:
    task = get_task("Pendulum-v1", g=12.0)
    assert task.make_env().unwrapped.g == 12.0
    assert task.config().horizon == 35  # the thesis settings still apply


def test_shaping_is_the_same_for_an_env_object_and_an_id(env_factory) -> None:
    env_id = "InvertedPendulumBulletEnv-v0"
    from_id = get_task(env_id).make_env()
    task = Task.from_env(env_factory(env_id))
    from_object = task.wrap(env_factory(env_id))
    assert isinstance(from_id, ShapedRewardWrapper) and isinstance(from_object, ShapedRewardWrapper)
    assert task.wrap(from_object) is from_object  # never shaped twice
    returns = []
    for env in (from_id, from_object):
        env.reset(seed=1)
        returns.append([env.step(np.full(1, 0.3, np.float32))[1] for _ in range(5)])
    np.testing.assert_allclose(returns[0], returns[1], rtol=1e-12)
    from_id.close()
