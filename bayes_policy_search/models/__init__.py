"""Models: random Fourier features, Bayesian linear regression, the fitted regressor."""

from bayes_policy_search.models.blr import BLRPosterior, NumericalWarning
from bayes_policy_search.models.features import RandomFourierFeatures
from bayes_policy_search.models.regressor import BLRRegressor, FitResult

__all__ = [
    "BLRPosterior",
    "BLRRegressor",
    "FitResult",
    "NumericalWarning",
    "RandomFourierFeatures",
]
