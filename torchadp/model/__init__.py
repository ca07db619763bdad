"""The model of the paper: the identifier (Section III), the critic and the tracking controller (IV)."""

from .critic import Critic
from .identifier import Identifier
from .input_gain import InputGainSet
from .tracking import ControlSample, TrackingController

__all__ = ["ControlSample", "Critic", "Identifier", "InputGainSet", "TrackingController"]
