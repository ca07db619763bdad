"""The controller's online state, and its samples: what the real plant's and the simulator's loops share.

:class:`ControllerState` holds the held control and reaches the modules' and
laws' tensors that change from sample to sample; it takes samples through
:meth:`OnlineStep.sample <torchadp.OnlineStep.sample>`, the same code the
compiled chunk runs. :class:`~torchadp.SampledController` (a real plant) and
:class:`~torchadp.OnlineLoop` (a simulated one) are built on it.
"""

from __future__ import annotations

import warnings

import torch

from ..compile import internals
from ..model.tracking import TrackingController
from ..optim import AdaptiveLaw, ParameterEstimationError
from ..optim.base import EIGENVALUE_KEYS
from ..utils import validation as check
from .step import OnlineStep


def _warn_on_carry_over(ident, critic, identifier_law, critic_law, improvement=None):
    carried = [f"{name}'s P, Q" for name, law in (("identifier_law", identifier_law),
                                                  ("critic_law", critic_law))
               if law is not None and law.stepped]
    if improvement is not None and improvement.C_last is not None:
        carried.append("policy_improvement's record")
    carried += [f"{name} (not {start})" for name, value, start, initial in (
        ("C_hat", ident.C_hat, "C0", ident.C0), ("W_hat", critic.W_hat, "W0", critic.W0))
        if not torch.equal(value, initial)]
    if carried:
        warnings.warn(f"this loop starts from an earlier run's state: {', '.join(carried)} carry "
                      f"over. For a fresh run call controller.reset() and reset() on each law "
                      f"(and on the policy improvement); "
                      f"to continue on purpose pass carry_over=True", UserWarning, stacklevel=4)


def check_input_bounds(ident, identifier_law) -> None:
    """``ValueError`` unless a law on an identifier that learns ``B`` projects into its box."""
    if identifier_law is None:
        return
    group = identifier_law.param_groups[0]
    bounds = {k: group.get(k) for k in ("lower", "upper")}
    if not isinstance(identifier_law, ParameterEstimationError) or any(
            not isinstance(bounds[k], torch.Tensor) or not torch.equal(
                bounds[k].to(ident.bounds[k]), ident.bounds[k]) for k in bounds):
        raise ValueError("an identifier that learns its input matrix (input_set) needs a "
                         "ParameterEstimationError law that keeps B_hat in that set: "
                         "ParameterEstimationError([identifier.C_hat], gain, "
                         "**identifier.bounds)")


class ControllerState:
    """The controller's online state and its samples.

    Holds the held control ``u`` and reaches the tensors of the modules and
    laws that change from sample to sample (the identifier's filters, ``C_hat``,
    ``W_hat``, each law's state): :meth:`live` gives them as one flat dict
    (the keys of :class:`~torchadp.OnlineStep`), :meth:`put` writes such a dict
    back, :meth:`start` takes the first sample and :meth:`take` every later
    one through :meth:`OnlineStep.sample <torchadp.OnlineStep.sample>`.

    Parameters
    ----------
    controller : TrackingController
    identifier_law, critic_law : AdaptiveLaw or None
        Laws on the controller's own ``C_hat`` and ``W_hat``; None freezes it.
    dt : float
        Sample step.
    critic_gate : float, optional
        As for :class:`~torchadp.OnlineLoop`.
    """

    def __init__(self, controller: TrackingController, identifier_law: AdaptiveLaw | None,
                 critic_law: AdaptiveLaw | None, dt: float, critic_gate: float | None = None):
        if not isinstance(controller, TrackingController):
            raise ValueError(f"controller must be a TrackingController, got "
                             f"{type(controller).__name__}")
        ident, critic = controller.identifier, controller.critic
        self.dt = check.positive_float("dt", dt)
        for name, law, param in (("identifier_law", identifier_law, ident.C_hat),
                                 ("critic_law", critic_law, critic.W_hat)):
            if law is not None and not isinstance(law, AdaptiveLaw):
                raise ValueError(f"{name} must be an AdaptiveLaw (torchadp.optim) or None, got "
                                 f"{type(law).__name__}")
            if law is not None and law.estimate is not param:
                raise ValueError(f"{name} must be a law on the controller's own estimate "
                                 f"({'identifier.C_hat' if param is ident.C_hat else 'critic.W_hat'})")
        if ident.learns_input:
            check_input_bounds(ident, identifier_law)
        if critic_gate is not None:
            critic_gate = check.positive_float("critic_gate", critic_gate)
            if not isinstance(identifier_law, ParameterEstimationError):
                raise ValueError("critic_gate needs a ParameterEstimationError identifier_law "
                                 "(it gates on that law's online error bound)")
        self.controller, self.identifier_law, self.critic_law = controller, identifier_law, \
            critic_law
        self.critic_gate = critic_gate
        self.u = None  # the control held since the last sample
        self.learning = None  # the gate's mask at the last sample (gated critic)
        # tensors a sample changes in place (views of the modules' own)
        self.inplace = {"C_hat": ident.C_hat.detach(), "W_hat": critic.W_hat.detach(),
                        **{f"identifier.{k}": getattr(ident, k) for k in ident.STATE}}
        self._steps = {}  # samples over intervals of a multiple of dt: {multiple: OnlineStep}
        self._at_bound = None  # (B,): runs whose learnt B_hat was on its box's boundary

    def step_over(self, multiple: int = 1) -> OnlineStep:
        """The :class:`~torchadp.OnlineStep` of a sample ``multiple * dt`` after the last one."""
        if multiple not in self._steps:
            self._steps[multiple] = OnlineStep(None, self.controller, self.identifier_law,
                                               self.critic_law, multiple * self.dt,
                                               self.critic_gate)
        return self._steps[multiple]

    def live(self) -> dict:
        """References to every tensor of the controller that changes from sample to sample."""
        live = {"u": self.u, **self.inplace}
        for name, law in (("identifier_law", self.identifier_law),
                          ("critic_law", self.critic_law)):
            if law is not None:
                live.update({f"{name}.{k}": v for k, v in law.state[law.estimate].items()
                             if isinstance(v, torch.Tensor) and k not in EIGENVALUE_KEYS})
        return live

    def put(self, values: dict, rows=None) -> None:
        """Write ``values`` (keys of :meth:`live`) back into the state (only ``rows`` if given)."""
        current = None if rows is None else ControllerState.live(self)
        targets, sources = [], []
        for key, value in values.items():
            if rows is not None:
                value = torch.where(rows.view(-1, *([1] * (value.ndim - 1))), value,
                                    current[key])
            if key == "u":
                self.u = value
            elif key in self.inplace:
                targets.append(self.inplace[key])
                sources.append(value)
            else:
                name, k = key.split(".", 1)
                law = getattr(self, name)
                law.state[law.estimate][k] = value
                for cached in EIGENVALUE_KEYS:
                    law.state[law.estimate].pop(cached, None)
        if targets:
            internals.copy_all_(targets, sources)

    def start(self, xm, ref, feedforward, probe=None) -> None:
        """The first sample: the filters start at ``xm``, the laws take their first samples."""
        ctrl, dt = self.controller, self.dt
        ident = ctrl.identifier
        ident.start(xm)
        if self.identifier_law is not None:  # no control held before the first sample
            self.identifier_law.step(*self.identifier_law.identifier_sample(
                ident, ident.filters(), xm.new_zeros(xm.shape[0], ident.m)), dt)
        cs = ctrl(xm, ref[0], ref[1], f_x=ident.f_x, f_xd=ref[2], feedforward=feedforward,
                  hold=dt)
        if self.critic_law is not None:
            self.critic_law.step(cs.xi, cs.target, dt)
            if self.critic_gate is not None:
                self.learning = self.identifier_law.error_bound_below(self.critic_gate)
                self.critic_law.restart(~self.learning)
        self.u = cs.u if probe is None else cs.u + probe

    def take(self, xm, ref, feedforward, probe=None) -> dict:
        """The next sample, at the measurement ``xm``; its ``out``."""
        new, out = self.step_over(1).sample(self.live(), xm, ref, feedforward, probe)
        self.put(new)
        self.learning = out["learning"]
        return out

    def input_bound_news(self, C_hat: torch.Tensor) -> list:
        """Runs whose learnt ``B_hat`` (of ``C_hat``) has newly come to its box's boundary.

        The identifier law's projection holds it there (:meth:`Identifier.input_at_bound
        <torchadp.Identifier.input_at_bound>`); a run is told again after it has left it.
        """
        ident = self.controller.identifier
        if not ident.learns_input:
            return []
        at = ident.input_at_bound(C_hat)
        news = at if self._at_bound is None else at & ~self._at_bound
        self._at_bound = at
        return news.nonzero().flatten().tolist()

    def warn_on_carry_over(self, improvement=None) -> None:
        """Warn where the modules and laws hold an earlier run's state (see ``carry_over``)."""
        ctrl = self.controller
        _warn_on_carry_over(ctrl.identifier, ctrl.critic, self.identifier_law, self.critic_law,
                            improvement)

    def state_dict(self) -> dict:
        """The modules', the laws' and the held control's state."""
        return {"u": self.u, "controller": self.controller.state_dict(),
                **{name: None if getattr(self, name) is None else getattr(self, name).state_dict()
                   for name in ("identifier_law", "critic_law")}}

    def load_state_dict(self, state: dict) -> None:
        self.u = state["u"]
        self.controller.load_state_dict(state["controller"])
        for name in ("identifier_law", "critic_law"):
            if getattr(self, name) is not None:
                getattr(self, name).load_state_dict(state[name])


__all__ = ["ControllerState"]
