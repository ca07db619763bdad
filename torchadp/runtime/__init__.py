"""Running the method: one sample, the simulated loop around it, and the real plant's controller.

One sample (:mod:`.step`) is a pure function of the online state; the
simulated loop (:mod:`.loop`) composes the plant's integration
(:mod:`.simulator`), the controller's state (:mod:`.controller_state`), the
compiled chunks (:mod:`.chunked`), the recorder, the checkpoints and the
bookkeeping; the sampled controller (:mod:`.sampled`) takes the same samples
from a real plant's measurements.
"""

from .loop import OnlineLoop, simulate
from .recorder import Trajectory
from .sampled import Report, SampledController
from .signals import HeldUniformNoise, SumOfSinusoids, VamvoudakisLewisProbe
from .step import OnlineStep, rk4_step

__all__ = ["HeldUniformNoise", "OnlineLoop", "OnlineStep", "Report", "SampledController",
           "SumOfSinusoids", "Trajectory", "VamvoudakisLewisProbe", "rk4_step", "simulate"]
