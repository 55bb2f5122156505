"""Agents with the stable-baselines3 surface: learn / predict / save / load."""

from agents.bps import BayesPolicySearchAgent

__all__ = ["BayesPolicySearchAgent"]
