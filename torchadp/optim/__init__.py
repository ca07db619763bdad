"""Adaptive laws as non-gradient ``torch.optim.Optimizer`` subclasses."""

from .pee import ParameterEstimationError, law_step, regression_sample, regressor_filter_step

__all__ = ["ParameterEstimationError", "law_step", "regression_sample", "regressor_filter_step"]
