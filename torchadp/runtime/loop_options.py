"""The online loop's options, checked: each bad one raises ``ValueError`` naming it."""

from __future__ import annotations

import warnings

from ..improvement import PolicyImprovement
from ..monitor.guard import ExcitationWatch, FaultGuard
from ..optim import ParameterEstimationError
from ..utils import validation as check


def check_improvement(policy_improvement, identifier_law) -> None:
    """Raise ``ValueError`` for a policy improvement that is not one, or gated without a PEE law."""
    if policy_improvement is not None and not isinstance(policy_improvement,
                                                         PolicyImprovement):
        raise ValueError(f"policy_improvement must be a PolicyImprovement "
                         f"(torchadp.improvement) or None, got "
                         f"{type(policy_improvement).__name__}")
    if policy_improvement is not None and policy_improvement.gate is not None and not \
            isinstance(identifier_law, ParameterEstimationError):
        raise ValueError("a policy_improvement with a gate needs a ParameterEstimationError "
                         "identifier_law (it gates on that law's online error bound); give "
                         "it gate=None to improve without one")


def check_loop_options(ident, identifier_law, dt, *, log_every, record_every, policy_improvement,
                 checkpoint_every, checkpoint_path, guard, excitation_watch, progress,
                 callback=None, callback_every=1.0) -> None:
    """Raise ``ValueError`` for an :class:`~torchadp.OnlineLoop` option out of its range or type.

    Warns where ``dt`` is more than twice the filter constant.
    """
    for name, every in (("log_every", log_every), ("record_every", record_every)):
        if isinstance(every, bool) or not isinstance(every, int) or every < 1:
            raise ValueError(f"{name} must be a positive integer, got {every!r}")
    check_improvement(policy_improvement, identifier_law)
    if dt > 2 * ident.k:
        warnings.warn(f"dt = {dt} is more than twice the filter constant k = {ident.k}: the "
                      f"filters (4) are then shorter than a sample and smooth nothing",
                      stacklevel=3)
    if checkpoint_every is not None:
        check.positive_float("checkpoint_every", checkpoint_every)
        if checkpoint_path is None:
            raise ValueError("checkpoint_every needs a checkpoint_path")
    for name, value in (("guard", guard), ("excitation_watch", excitation_watch)):
        want = FaultGuard if name == "guard" else ExcitationWatch
        if value is not None and not isinstance(value, want):
            raise ValueError(f"{name} must be a {want.__name__} or None, got {value!r}")
    if not isinstance(progress, bool):
        raise ValueError(f"progress must be True or False, got {progress!r}")
    if callback is not None and not callable(callback):
        raise ValueError(f"callback must be callable (it is called as callback(loop)) or None, "
                         f"got {callback!r}")
    check.positive_float("callback_every", callback_every)
