"""Policy search optimisers: CMA-ES around the ``cma`` package."""

from __future__ import annotations

from bayes_policy_search.optim.cmaes import CMAESConfig, CMAESResult, CMAESTrainer

__all__ = ["CMAESConfig", "CMAESResult", "CMAESTrainer"]
