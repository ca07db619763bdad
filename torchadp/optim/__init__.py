"""Adaptive laws as non-gradient ``torch.optim.Optimizer`` subclasses.

:class:`AdaptiveLaw` is the extension point (its docstring holds the contract);
:class:`ParameterEstimationError` is the paper's law, the others are the
baselines it is compared with (``experiments/compare_laws.py``).
"""

from .base import AdaptiveLaw, regression_sample
from .gradient import NormalisedGradient
from .observer import ObserverGradient
from .off_trajectory import OffTrajectorySamples
from .pee import ParameterEstimationError, law_step, regressor_filter_step
from .rls import RecursiveLeastSquares

__all__ = ["AdaptiveLaw", "NormalisedGradient", "ObserverGradient", "OffTrajectorySamples",
           "ParameterEstimationError", "RecursiveLeastSquares", "law_step", "regression_sample",
           "regressor_filter_step"]
