"""Agents with the stable-baselines3 surface: learn / predict(obs, state, episode_start) /
save / load. ``BayesPolicySearchAgent`` is the thesis's method; ``DDPGAgent`` the SB3 baseline."""

from agents.bps import BayesPolicySearchAgent, BeliefState
from agents.ddpg import DDPGAgent

__all__ = ["BayesPolicySearchAgent", "BeliefState", "DDPGAgent"]
