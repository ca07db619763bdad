"""Watching a run: fault and excitation checks, loggers and their charts, figures of merit."""

from . import metrics
from .guard import Divergence, ExcitationWarning, ExcitationWatch, FaultGuard
from .loggers import Logger, MemoryLogger, NullLogger, TensorBoardLogger

__all__ = ["Divergence", "ExcitationWarning", "ExcitationWatch", "FaultGuard", "Logger",
           "MemoryLogger", "NullLogger", "TensorBoardLogger", "metrics"]
