"""Torch reward functions and reset distributions of the thesis environments.

Every reward function has the signature ``reward_fn(s, a, s_next) -> r`` with ``s, s_next:
(..., S)`` and ``a: (..., A)`` (leading dims broadcast), returns ``r: (...,)``, is pure torch and
works for any float dtype and device. Each one reproduces what the installed env's ``step``
computes, read from its source (gymnasium 1.x classic control, pybullet-envs-gymnasium 0.6); the
comments say which details matter.

Every start-state function has the signature ``start_state_fn(P, generator) -> (P, S)``: a
float64 CPU tensor drawn from the env's default reset distribution (no ``options``), in
observation space. Samples keep float64 precision; the env's own observations are the same
values rounded to float32.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor

# ---------------------------------------------------------------------------------------------
# shared checks


def _check_last_dim(name: str, x: Tensor, size: int, env_id: str) -> None:
    if x.dim() == 0 or x.shape[-1] != size:
        raise ValueError(
            f"{env_id} reward: {name} must have shape (..., {size}), got {tuple(x.shape)}; "
            f"pass observations/actions of this env with the feature dim last."
        )


def _uniform(
    P: int, n: int, low: float, high: float, generator: torch.Generator, env_id: str
) -> Tensor:
    """(P, n) float64 draws from U[low, high) on the CPU, like numpy's ``uniform``."""
    if isinstance(P, bool) or not isinstance(P, int) or P < 0:
        raise ValueError(
            f"{env_id} start states: P must be a non-negative int, got {P!r}; pass the number "
            f"of particles as an int."
        )
    if not isinstance(generator, torch.Generator) or generator.device.type != "cpu":
        raise ValueError(
            f"{env_id} start states: need a CPU torch.Generator, got {generator!r}; pass "
            f"torch.Generator().manual_seed(seed) (start states are drawn on the CPU)."
        )
    u = torch.rand(P, n, generator=generator, dtype=torch.float64)
    return low + (high - low) * u


# ---------------------------------------------------------------------------------------------
# Pendulum-v1 (gymnasium/envs/classic_control/pendulum.py)
#
# step(): u = clip(u, -2, 2)[0]; costs = angle_normalize(th)**2 + 0.1*thdot**2 + 0.001*u**2,
# with th, thdot the PRE-step state. Observation: [cos th, sin th, thdot]. atan2 of (sin, cos)
# returns the angle in (-pi, pi], angle_normalize in [-pi, pi): they differ only at +-pi, where
# the square is the same. Observations are float32, so the reward recomputed from an
# observation matches env.step to ~1e-6, and to ~1e-15 from the float64 internal state.

PENDULUM_MAX_TORQUE = 2.0
PENDULUM_MAX_START_SPEED = 1.0  # reset: th ~ U(-pi, pi), thdot ~ U(-1, 1)


def pendulum_reward(s: Tensor, a: Tensor, s_next: Tensor) -> Tensor:
    """Pendulum-v1 reward. s: (..., 3) [cos th, sin th, thdot], a: (..., 1) torque -> (...,)."""
    _check_last_dim("s", s, 3, "Pendulum-v1")
    _check_last_dim("a", a, 1, "Pendulum-v1")
    th = torch.atan2(s[..., 1], s[..., 0])
    thdot = s[..., 2]
    u = a[..., 0].clamp(-PENDULUM_MAX_TORQUE, PENDULUM_MAX_TORQUE)  # the env clips first
    return -(th**2 + 0.1 * thdot**2 + 0.001 * u**2)


def pendulum_start_states(P: int, generator: torch.Generator) -> Tensor:
    """P draws of Pendulum-v1's reset observation [cos th, sin th, thdot]: (P, 3) float64."""
    th = _uniform(P, 1, -math.pi, math.pi, generator, "Pendulum-v1")
    thdot = _uniform(
        P, 1, -PENDULUM_MAX_START_SPEED, PENDULUM_MAX_START_SPEED, generator, "Pendulum-v1"
    )
    return torch.cat([torch.cos(th), torch.sin(th), thdot], dim=-1)


# ---------------------------------------------------------------------------------------------
# MountainCarContinuous-v0 (gymnasium/envs/classic_control/continuous_mountain_car.py)
#
# step(): the force is clipped to [-1, 1] for the DYNAMICS, but the reward uses the UNCLIPPED
# action: reward = 100 * terminated - 0.1 * action[0]**2. terminated is decided on the
# POST-step state: position >= 0.45 and velocity >= goal_velocity (0 by default; a
# goal_velocity passed to make is not reflected here). The env's state is float32 after the
# first step and numpy 2 compares a float32 against the Python float 0.45 as float32(0.45) =
# 0.449999988..., so that is the threshold that reproduces the env on its float32 observations.
# (Only with float64 actions the env computes the step in float64 before storing float32; then
# a post-step position within ~1e-8 of the goal can be judged differently. Measure ~zero.)

MOUNTAIN_CAR_GOAL_POSITION = float(np.float32(0.45))
MOUNTAIN_CAR_GOAL_VELOCITY = 0.0
MOUNTAIN_CAR_START_LOW, MOUNTAIN_CAR_START_HIGH = -0.6, -0.4  # reset: pos ~ U(-0.6, -0.4), vel 0


def mountain_car_terminal(s: Tensor, a: Tensor, s_next: Tensor) -> Tensor:
    """MountainCarContinuous-v0 ``terminated`` (the goal is reached): (...,) bool."""
    _check_last_dim("s_next", s_next, 2, "MountainCarContinuous-v0")
    return (s_next[..., 0] >= MOUNTAIN_CAR_GOAL_POSITION) & (
        s_next[..., 1] >= MOUNTAIN_CAR_GOAL_VELOCITY
    )


def mountain_car_reward(s: Tensor, a: Tensor, s_next: Tensor) -> Tensor:
    """MountainCarContinuous-v0 reward. s_next: (..., 2) [position, velocity], a: (..., 1)."""
    _check_last_dim("a", a, 1, "MountainCarContinuous-v0")
    reached = mountain_car_terminal(s, a, s_next)
    control = a[..., 0] ** 2  # not clipped: the env penalises the action it was given
    return 100.0 * reached.to(control.dtype) - 0.1 * control


def mountain_car_start_states(P: int, generator: torch.Generator) -> Tensor:
    """P draws of MountainCarContinuous-v0's reset observation [position, 0]: (P, 2) float64."""
    pos = _uniform(
        P,
        1,
        MOUNTAIN_CAR_START_LOW,
        MOUNTAIN_CAR_START_HIGH,
        generator,
        "MountainCarContinuous-v0",
    )
    return torch.cat([pos, torch.zeros_like(pos)], dim=-1)


# ---------------------------------------------------------------------------------------------
# InvertedPendulumBulletEnv-v0 / InvertedPendulumSwingupBulletEnv-v0
# (pybullet_envs_gymnasium/robot_pendula.py, gym_pendulum_envs.py)
#
# Observation: [x, vx, cos th, sin th, thdot] from the joint states AFTER the step. The balance
# task pays a constant 1 and terminates at |th| > 0.2; with no episode end in imagined rollouts
# that gives a flat fitness, hence the shaping cos(th) of the post-step angle (thesis 4.2). The
# swing-up task's true reward is exactly that: np.cos(theta) after the step.
# Reset: the first reset saves the simulator state and later resets restore it, so the cart is
# at x = 0 at rest; the hinge is set to th ~ U(-0.1, 0.1) (swing-up: 3.1415 + U(-0.1, 0.1)) with
# zero velocity.

BULLET_START_ANGLE = 0.1
BULLET_SWINGUP_OFFSET = 3.1415  # sic: the env's constant, not math.pi


def cos_pole_angle_reward(s: Tensor, a: Tensor, s_next: Tensor) -> Tensor:
    """cos of the post-step pole angle. s_next: (..., 5) [x, vx, cos th, sin th, thdot]."""
    _check_last_dim("s_next", s_next, 5, "InvertedPendulumBulletEnv-v0")
    return s_next[..., 2]


BULLET_POLE_LIMIT = 0.2  # the balance task terminates at |th| > 0.2 (gym_pendulum_envs.py)


def inverted_pendulum_terminal(s: Tensor, a: Tensor, s_next: Tensor) -> Tensor:
    """InvertedPendulumBulletEnv-v0 ``terminated``, |th| > 0.2 after the step: (...,) bool.

    The env tests its internal float64 angle; from the float32 observation this agrees except
    within about 1e-7 of the limit."""
    _check_last_dim("s_next", s_next, 5, "InvertedPendulumBulletEnv-v0")
    return torch.atan2(s_next[..., 3], s_next[..., 2]).abs() > BULLET_POLE_LIMIT


BULLET_RAIL_LIMIT = 1.0  # the cart's slider joint range is [-1, 1] (both pendulums' MJCF)


def bullet_rail_end(s: Tensor, a: Tensor, s_next: Tensor) -> Tensor:
    """The cart at an end of its rail, ``|x'| >= 1`` (x is the first observation of both
    PyBullet pendulums): (...,) bool. Not the env's termination: the walls at the rail's ends
    stop the cart, a discontinuity the smooth dynamics model cannot learn (thesis 4.2), and a
    cart that reaches one at speed drops the pole within a few steps."""
    return s_next[..., 0].abs() >= BULLET_RAIL_LIMIT


def _single_pole_start(P: int, generator: torch.Generator, offset: float, env_id: str) -> Tensor:
    th = offset + _uniform(P, 1, -BULLET_START_ANGLE, BULLET_START_ANGLE, generator, env_id)
    zero = torch.zeros_like(th)
    return torch.cat([zero, zero, torch.cos(th), torch.sin(th), zero], dim=-1)


def inverted_pendulum_start_states(P: int, generator: torch.Generator) -> Tensor:
    """P draws of InvertedPendulumBulletEnv-v0's reset observation: (P, 5) float64."""
    return _single_pole_start(P, generator, 0.0, "InvertedPendulumBulletEnv-v0")


def inverted_pendulum_swingup_start_states(P: int, generator: torch.Generator) -> Tensor:
    """P draws of InvertedPendulumSwingupBulletEnv-v0's reset observation: (P, 5) float64."""
    return _single_pole_start(
        P, generator, BULLET_SWINGUP_OFFSET, "InvertedPendulumSwingupBulletEnv-v0"
    )


# ---------------------------------------------------------------------------------------------
# InvertedDoublePendulumBulletEnv-v0
#
# Observation: [x, vx, pos_x, cos th, sin th, thdot, cos g, sin g, gdot]. step(): reward =
# 10 - 0.01 * pos_x**2 - (pos_y + 0.3 - 2)**2 with (pos_x, pos_y) the x and z of pole2's centre
# of mass from pybullet's getLinkState. getLinkState without computeForwardKinematics returns
# the link frames cached at the START of stepSimulation, so pos_x, pos_y (and the termination
# test, and observation entry 2) belong to the PRE-step state s. Forward kinematics of the MJCF
# (links 0.6 and 0.6, centres of mass half way, lengths as pybullet stores them, in float32):
#   pos_x = x + L1 sin th + l2 sin(th + g),   pos_y = L1 cos th + l2 cos(th + g).
# Checked against getLinkState to 1e-15 from the joint states. Observations are float32, so
# from observations the reward matches to ~1e-6.
# Reset: cart at x = 0 at rest (restored state), th, g ~ U(-0.1, 0.1) each, zero velocities;
# entry 2 is then the forward kinematics of the reset angles.

DOUBLE_POLE_HALF = float(np.float32(0.3))  # l2: hinge2 -> pole2 centre of mass
DOUBLE_POLE_L1 = 2.0 * DOUBLE_POLE_HALF  # hinge -> hinge2
DOUBLE_POLE_ALIVE_BONUS = 10.0
DOUBLE_POLE_TARGET_HEIGHT = 2.0 - 0.3  # pos_y + 0.3 - 2 in the env


def _double_pole_tip(
    x: Tensor, c1: Tensor, s1: Tensor, c2: Tensor, s2: Tensor
) -> tuple[Tensor, Tensor]:
    """(pos_x, pos_y) of pole2's centre of mass from cart x and the cos/sin of both angles."""
    s12 = s1 * c2 + c1 * s2  # sin(th + g)
    c12 = c1 * c2 - s1 * s2  # cos(th + g)
    pos_x = x + DOUBLE_POLE_L1 * s1 + DOUBLE_POLE_HALF * s12
    pos_y = DOUBLE_POLE_L1 * c1 + DOUBLE_POLE_HALF * c12
    return pos_x, pos_y


def inverted_double_pendulum_reward(s: Tensor, a: Tensor, s_next: Tensor) -> Tensor:
    """InvertedDoublePendulumBulletEnv-v0 reward, a function of the pre-step s: (..., 9)."""
    _check_last_dim("s", s, 9, "InvertedDoublePendulumBulletEnv-v0")
    pos_x, pos_y = _double_pole_tip(s[..., 0], s[..., 3], s[..., 4], s[..., 6], s[..., 7])
    dist_penalty = 0.01 * pos_x**2 + (pos_y - DOUBLE_POLE_TARGET_HEIGHT) ** 2
    return DOUBLE_POLE_ALIVE_BONUS - dist_penalty


DOUBLE_POLE_MIN_HEIGHT = 1.0 - 0.3  # the env ends the episode once pos_y + 0.3 <= 1


def inverted_double_pendulum_terminal(s: Tensor, a: Tensor, s_next: Tensor) -> Tensor:
    """InvertedDoublePendulumBulletEnv-v0 ``terminated``: pole2's centre of mass at or below
    0.7, judged, like the reward, on the PRE-step state s (see above): (...,) bool.

    From the float32 observation this agrees with the env except within about 1e-6 of 0.7."""
    _check_last_dim("s", s, 9, "InvertedDoublePendulumBulletEnv-v0")
    _, pos_y = _double_pole_tip(s[..., 0], s[..., 3], s[..., 4], s[..., 6], s[..., 7])
    return pos_y <= DOUBLE_POLE_MIN_HEIGHT


def inverted_double_pendulum_start_states(P: int, generator: torch.Generator) -> Tensor:
    """P draws of InvertedDoublePendulumBulletEnv-v0's reset observation: (P, 9) float64."""
    env_id = "InvertedDoublePendulumBulletEnv-v0"
    angles = _uniform(P, 2, -BULLET_START_ANGLE, BULLET_START_ANGLE, generator, env_id)
    c, s = torch.cos(angles), torch.sin(angles)
    zero = torch.zeros(P, dtype=torch.float64)
    pos_x, _ = _double_pole_tip(zero, c[:, 0], s[:, 0], c[:, 1], s[:, 1])
    cols = [zero, zero, pos_x, c[:, 0], s[:, 0], zero, c[:, 1], s[:, 1], zero]
    return torch.stack(cols, dim=-1)
