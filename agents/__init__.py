"""Agents with the stable-baselines3 surface: learn / predict(obs, state, episode_start) /
save / load. ``BayesPolicySearchAgent`` is the thesis's method; ``DDPGAgent`` the SB3
baseline; ``PILCOAgent`` and ``DeepPILCOAgent`` the thesis's 4.3 baselines."""

from agents.bps import BayesPolicySearchAgent, BeliefState
from agents.ddpg import DDPGAgent
from agents.deep_pilco import DeepPILCOAgent
from agents.pilco import PILCOAgent

__all__ = ["BayesPolicySearchAgent", "BeliefState", "DDPGAgent", "DeepPILCOAgent", "PILCOAgent"]
