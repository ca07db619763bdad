"""torchadp: online adaptive optimal tracking control (Na & Herrmann, 2014) in PyTorch.

The public surface: bases for the identifier regressor and the critic, the
parameter-estimation-error law and its baselines as non-gradient optimizers, the identifier,
critic and tracking controller modules, the online loop, and loggers.

The package is laid out by role (``docs/architecture.md``), each room importing only
those below it: :mod:`.utils` (checks, files, threads), :mod:`.compile` (torch's
internals, compiled packages, small solves), :mod:`.bases`, :mod:`.model` and
:mod:`.optim`, :mod:`.improvement`, :mod:`.monitor`, and :mod:`.runtime` on top.
"""

import sys as _sys

from . import bases, improvement, optim
from .compile import packages as aot
from .model import ControlSample, Critic, Identifier, InputGainSet, TrackingController
from .monitor import (Divergence, ExcitationWarning, ExcitationWatch, FaultGuard, Logger,
                      MemoryLogger, NullLogger, TensorBoardLogger, metrics)
from .optim import (AdaptiveLaw, NormalisedGradient, ObserverGradient, OffTrajectorySamples,
                    ParameterEstimationError, RecursiveLeastSquares)
from .runtime import (HeldUniformNoise, OnlineLoop, OnlineStep, Report, SampledController,
                      SumOfSinusoids, Trajectory, VamvoudakisLewisProbe, rk4_step, simulate)
from .utils.checkpoint import save_atomic
from .utils.validation import positive_float

# the public module paths of the flat layout: ``import torchadp.aot`` is the packages' module
_sys.modules[f"{__name__}.aot"] = aot
_sys.modules[f"{__name__}.metrics"] = metrics

__all__ = [
    "aot", "bases", "improvement", "metrics", "optim", "Critic", "Identifier", "Logger",
    "MemoryLogger", "NullLogger", "TensorBoardLogger", "Trajectory", "rk4_step", "simulate",
    "OnlineLoop", "FaultGuard", "ExcitationWatch", "ExcitationWarning", "Divergence",
    "save_atomic", "AdaptiveLaw", "ParameterEstimationError", "NormalisedGradient",
    "RecursiveLeastSquares", "ObserverGradient", "OffTrajectorySamples", "SampledController",
    "Report", "HeldUniformNoise", "SumOfSinusoids", "VamvoudakisLewisProbe", "ControlSample",
    "TrackingController", "OnlineStep", "positive_float", "InputGainSet",
]
__version__ = "0.1.0"
