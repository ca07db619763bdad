"""torchadp: online adaptive optimal tracking control (Na & Herrmann, 2014) in PyTorch.

The public surface: bases for the identifier regressor and the critic, the
parameter-estimation-error law and its baselines as non-gradient optimizers, the identifier,
critic and tracking controller modules, the online loop, and loggers.
"""

from . import aot, bases, improvement, metrics, optim
from ._validation import positive_float
from .critic import Critic
from .identifier import Identifier
from .checkpoint import save_atomic
from .guard import Divergence, ExcitationWarning, ExcitationWatch, FaultGuard
from .loggers import Logger, MemoryLogger, NullLogger, TensorBoardLogger
from .off_trajectory import OffTrajectorySamples
from .loop import OnlineLoop, Trajectory, simulate
from .sampled import Report, SampledController
from .optim import (AdaptiveLaw, NormalisedGradient, ObserverGradient, ParameterEstimationError,
                    RecursiveLeastSquares)
from .signals import HeldUniformNoise, SumOfSinusoids, VamvoudakisLewisProbe
from .step import OnlineStep, rk4_step
from .tracking import ControlSample, TrackingController

__all__ = [
    "aot", "bases", "improvement", "metrics", "optim", "Critic", "Identifier", "Logger", "MemoryLogger", "NullLogger",
    "TensorBoardLogger", "Trajectory", "rk4_step", "simulate", "OnlineLoop", "FaultGuard",
    "ExcitationWatch", "ExcitationWarning", "Divergence", "save_atomic", "AdaptiveLaw",
    "ParameterEstimationError", "NormalisedGradient", "RecursiveLeastSquares", "ObserverGradient",
    "OffTrajectorySamples", "SampledController", "Report", "HeldUniformNoise", "SumOfSinusoids", "VamvoudakisLewisProbe", "ControlSample", "TrackingController", "OnlineStep", "positive_float",
]
__version__ = "0.1.0"
