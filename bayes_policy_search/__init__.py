"""bayes-policy-search: model-based Bayesian policy search (T. Tse, "Model-Based Bayesian
Sparse Sampling for Data Efficient Control", University of Waterloo, 2019) in PyTorch.

Data flow: task -> world model (RFF Bayesian linear regression) -> rollout engine (belief
tracking per particle) -> policy search (CMA-ES) -> policy -> env. The agents (Algorithm 2
with the stable-baselines3 surface) are in the top-level ``agents`` package.
"""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version

from bayes_policy_search.config import BPSConfig, RewardPrior
from bayes_policy_search.evaluation import evaluate, run_episode
from bayes_policy_search.models import BLRRegressor, RandomFourierFeatures
from bayes_policy_search.optim import CMAESConfig
from bayes_policy_search.policy import MLPPolicy
from bayes_policy_search.rollout import RolloutEngine
from bayes_policy_search.search import PolicySearch
from bayes_policy_search.tasks import THESIS_TASKS, Task, get_task, thesis_config
from bayes_policy_search.user_policy import ModulePolicy
from bayes_policy_search.world_model import WorldModel

try:
    __version__ = version("bayes-policy-search")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0+unknown"

__all__ = [
    "THESIS_TASKS",
    "BLRRegressor",
    "BPSConfig",
    "CMAESConfig",
    "MLPPolicy",
    "ModulePolicy",
    "PolicySearch",
    "RandomFourierFeatures",
    "RewardPrior",
    "RolloutEngine",
    "Task",
    "WorldModel",
    "__version__",
    "evaluate",
    "get_task",
    "run_episode",
    "thesis_config",
]
