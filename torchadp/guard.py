"""What counts as a fault or a loss of excitation during a run, and how each is reported."""

from __future__ import annotations

from dataclasses import dataclass

from . import _validation as check


@dataclass(frozen=True)
class FaultGuard:
    """What counts as a fault during a run, and what to do about one.

    Every step, the measurement, the plant state and the control must be
    finite with ``|entry| <= state_bound``, and ``C_hat``, ``W_hat`` finite
    with ``|entry| <= weight_bound``.

    Parameters
    ----------
    state_bound, weight_bound : float
        Bounds on the entries (> 0).
    on_fault : {'raise', 'mask'}
        ``'raise'``: write a checkpoint of the last good state (if the loop has
        a checkpoint path), flush the logger and raise :class:`Divergence`.
        ``'mask'``: freeze the faulty run at its last good state, report it
        (a warning, a logger event, ``Trajectory.extra['masked']``) and go on
        with the others; raise only when every run is masked.
    """

    state_bound: float = 1e6
    weight_bound: float = 1e6
    on_fault: str = "raise"

    def __post_init__(self):
        check.positive_float("state_bound", self.state_bound)
        check.positive_float("weight_bound", self.weight_bound)
        if self.on_fault not in ("raise", "mask"):
            raise ValueError(f"on_fault must be 'raise' or 'mask', got {self.on_fault!r}")


@dataclass(frozen=True)
class ExcitationWatch:
    """Report loss of excitation: ``P`` near singular for more than ``window`` s.

    Checked at every recorded sample, for the identifier's ``P1`` and the
    critic's ``P2`` (Remark 3, Lemma 3); each episode gives one
    :class:`ExcitationWarning` and one logger event. With ``relative=True``
    (the default) the measure is ``lambda_min(P)`` divided by the largest
    ``lambda_max(P)`` seen so far in the run: it does not depend on the size
    of the regressor, so one threshold means the same on every plant, and it
    falls both when ``P`` becomes ill-conditioned and when the data stop
    (``P`` then decays at the rate ``ell``). With ``relative=False`` it is
    ``lambda_min(P)`` itself. A report says that the law has stopped correcting the estimate
    along its least excited direction: an estimate that had already converged
    stays where it is (and the report can be ignored), one that had not stays
    wrong until excitation returns (probing, a richer reference).
    """

    threshold: float = 1e-9
    window: float = 1.0
    relative: bool = True

    def __post_init__(self):
        check.positive_float("threshold", self.threshold)
        check.positive_float("window", self.window)
        if not isinstance(self.relative, bool):
            raise ValueError(f"relative must be True or False, got {self.relative!r}")


class ExcitationWarning(UserWarning):
    """An estimator has lost persistent excitation."""


class Divergence(RuntimeError):
    """A run produced a non-finite or out-of-bound signal.

    Attributes: ``step``, ``time``, ``run`` (batch index), ``signal``,
    ``checkpoint`` (the path written, or None) and ``trajectory``: the
    :class:`Trajectory` recorded up to the last good step (no samples when
    the very first one failed).
    """

    def __init__(self, message, step, time, run, signal, checkpoint, trajectory=None):
        super().__init__(message)
        self.step, self.time, self.run, self.signal, self.checkpoint = (
            step, time, run, signal, checkpoint)
        self.trajectory = trajectory
