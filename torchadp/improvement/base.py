"""The extension point for policy improvement: :class:`PolicyImprovement`."""

from __future__ import annotations

import math

import torch

from ..utils import validation as check


#: what a gate is compared with (:class:`PolicyImprovement`'s ``gate_on``)
GATES = ("bound", "residual")


class PolicyImprovement:
    r"""Improves the critic's weights ``W_hat`` between samples of the online loop.

    The critic law (38) fits the HJB relation (33) along the trajectory; where
    the basis cannot hold ``V*`` (the paper's plant) its root need not be a
    good, or even a stabilising, policy, and once the tracking error is small
    its data vanish. A policy improvement instead lowers an objective
    :math:`\hat J(W)` that measures the policy itself through the identified
    model. The online loop (``OnlineLoop(policy_improvement=...)``) calls
    :meth:`improve` every ``every`` simulated seconds.

    The contract (what the loop and the tests rely on): a subclass implements

    * :meth:`objective` ``(controller, W (R, l), t, reference, scale (R,), runs
      (R,)) -> J_hat (R,)``: the cost of the policy of ``W`` for each of the
      runs ``runs`` (indices into the batch), through the controller's
      identified model (``C_hat[runs]``), at time ``t``; ``inf`` where it
      cannot be computed (the model's closed loop blows up);
    * :meth:`propose` ``(controller, W, t, reference, scale, runs) -> (W_new,
      J_new, J_old, converged)``: candidate weights, ``J_hat`` of the
      candidates and of ``W``, and whether each run's search has converged.

    Only the ready runs are passed (a batch whose runs are all done costs nothing).

    Built on them, :meth:`improve` decides when and what is taken:

    * a run is *ready* when the identifier has converged by its own online
      tests, no truth needed: ``C_hat`` has settled (moved by at most
      ``settle``, relative, since the previous call), and the relative
      error bound ``||M1||_F / (lambda_min(P1) ||C_hat||_F)`` of Remark 3 is
      below ``gate`` (it is infinite before the identifier has data, so a
      ``C_hat`` that stays at ``C0`` for want of data is not taken for a
      converged one); and when its model has moved since its last improvement
      by more than ``model_change``, or that improvement had not converged.
      The bound is a loose test, measured both ways: noise biases the
      filtered data ``P1``, ``Q1`` it measures ``C_hat`` against (on the
      paper's noise scenario it was 9e-4 at 8 s while ``C_hat`` was 5.5% off),
      and where ``lambda_min(P1)`` is small it overestimates (a linear plant
      of 32 states with probing: 0.05 to 0.2 from 14 to 20 s while ``C_hat``
      was 1.7% to 0.4% off; a tight gate never opens there). Settling is what
      decides; a model that moves on after an improvement brings the next;
    * a ready run takes ``W_new`` only where ``J_new`` is finite and lower than
      ``J_old``: the controller never switches to a policy the model calls
      worse.

    The bound is the test for a regressor that can hold the plant (the
    paper's). A generic basis cannot, and its features are nearly collinear
    where the run goes, so ``lambda_min(P1)`` is tiny and the bound stays far
    above any gate while the model predicts well; there the test is the
    prediction residual (``gate_on='residual'``, ``gate`` a few percent): the
    share of the filtered data the model leaves unexplained.

    Parameters
    ----------
    every : float, default 1.0
        Simulated seconds between calls.
    gate : float or None, default 0.5
        Relative error bound of the identifier below which a settled run is
        improved (or its relative prediction residual: ``gate_on``); None: no
        convergence test, every run is improved from the first call (the
        identifier law need not then be a
        :class:`~torchadp.optim.ParameterEstimationError`).
    gate_on : {'bound', 'residual'}, default 'bound'
        What ``gate`` is compared with: the relative Remark-3 bound
        ``||M1||_F / (lambda_min(P1) ||C_hat||_F)``, or the relative prediction
        residual ``sqrt(int |y - C_hat^T f_f|^2 / int |y|^2)`` (both
        exponentially weighted with the law's ``ell``; truth-free).
    settle : float, default 3e-3
        Relative change of ``C_hat`` over one call's period below which it has
        settled. On the paper's noise scenario ``C_hat`` moves 0.8% in the
        second to 8 s while still 5% off, and 0.14% in the second to 11 s, 0.03%
        off: a run waits for an accurate model rather than improving on a
        poor one and again as it moves.
    model_change : float, default 1e-2
        Relative change of ``C_hat`` since a run's last improvement that makes
        it ready again.
    """

    def __init__(self, every: float = 1.0, gate: float | None = 0.5, settle: float = 3e-3,
                 model_change: float = 1e-2, gate_on: str = "bound"):
        self.every = check.positive_float("every", every)
        self.gate = None if gate is None else check.positive_float("gate", gate)
        if gate_on not in GATES:
            raise ValueError(f"gate_on must be one of {GATES}, got {gate_on!r}")
        self.gate_on = gate_on
        self.settle = check.positive_float("settle", settle)
        self.model_change = check.positive_float("model_change", model_change)
        self.C_last = None     # (B, p, n): C_hat at each run's last improvement (nan: none)
        self.C_prev = None     # (B, p, n): C_hat at the previous call
        self.converged = None  # (B,): did that improvement converge
        self.history = []      # one dict per call that improved a run

    # -- what a subclass supplies ------------------------------------------------
    def objective(self, controller, W, t, reference, scale, runs) -> torch.Tensor:
        """``J_hat (R,)`` of the weights ``W (R, l)`` of ``runs`` at time ``t`` (see the class docstring)."""
        raise NotImplementedError

    def propose(self, controller, W, t, reference, scale, runs):
        """``(W_new, J_new, J_old, converged)``, each per run (see the class docstring)."""
        raise NotImplementedError

    def prepare(self, controller, reference) -> None:
        """Called once before a compiled loop's first chunk: a chance to start building what
        :meth:`propose` will need (a package, :func:`torchadp.aot.prepare`). Does nothing here."""

    # -- built on the above --------------------------------------------------------
    def reset(self) -> None:
        """Forget every earlier improvement, for a fresh run."""
        self.C_last = self.C_prev = self.converged = None
        self.history = []

    def state_dict(self) -> dict:
        return {"C_last": self.C_last, "C_prev": self.C_prev, "converged": self.converged,
                "history": list(self.history)}

    def load_state_dict(self, state: dict) -> None:
        self.C_last, self.C_prev = state["C_last"], state["C_prev"]
        self.converged = state["converged"]
        self.history = list(state["history"])

    def ready(self, controller, identifier_law) -> torch.Tensor:
        """Which runs are due for an improvement, ``(B,)`` of bool (see the class docstring)."""
        C_hat = controller.identifier.C_hat.detach()
        Bn = C_hat.shape[0]
        if self.C_last is None or self.C_last.shape != C_hat.shape:
            self.C_last = torch.full_like(C_hat, math.nan)
            self.C_prev = torch.full_like(C_hat, math.nan)
            self.converged = torch.zeros(Bn, dtype=torch.bool, device=C_hat.device)
        size = C_hat.flatten(1).norm(dim=1).clamp(min=torch.finfo(C_hat.dtype).tiny)

        def moved(since):  # nan where there is no earlier C_hat
            return (C_hat - since).flatten(1).norm(dim=1) / size

        due = ~(moved(self.C_last) <= self.model_change) | ~self.converged
        if self.gate is not None:
            if not hasattr(identifier_law, "error_bound"):
                raise ValueError("a policy improvement with a gate needs a "
                                 "ParameterEstimationError identifier law (its online error "
                                 "bound, or its prediction residual); pass gate=None to "
                                 "improve without one")
            measure = (identifier_law.error_bound() / size if self.gate_on == "bound"
                       else identifier_law.prediction_residual())
            due = due & (measure < self.gate) & (moved(self.C_prev) <= self.settle)
        self.C_prev = C_hat.clone()
        return due

    @torch.no_grad()
    def improve(self, controller, identifier_law, t: float, reference, scale,
                among: torch.Tensor | None = None) -> torch.Tensor:
        """Improve the ready runs' ``W_hat`` in place; returns which runs took new weights.

        ``scale (B,)``: the size of the tracking errors each run has seen (the
        starts of :meth:`objective` scale with it); ``reference``: the loop's
        ``t (K,) -> (xd, xd')``; ``among (B,)`` of bool: only these runs may
        be improved (the loop's runs not masked by a fault).
        """
        W_hat = controller.critic.W_hat
        ready = self.ready(controller, identifier_law)
        if among is not None:
            ready = ready & among
        if not bool(ready.any()):
            return torch.zeros_like(ready)
        runs = ready.nonzero().flatten()
        W_new, J_new, J_old, converged = self.propose(controller, W_hat.detach()[runs].clone(),
                                                      t, reference, scale[runs], runs)
        take = torch.isfinite(J_new) & (J_new < J_old)
        W_hat[runs] = torch.where(take[:, None], W_new, W_hat[runs])
        self.C_last[runs] = controller.identifier.C_hat.detach()[runs]
        self.converged[runs] = converged
        taken = torch.zeros_like(ready)
        taken[runs] = take
        record = {"t": t, "ready": ready.tolist(), "taken": taken.tolist()}
        for key, value in (("J_old", J_old), ("J_new", J_new)):  # per run, nan where not ready
            full = torch.full(ready.shape, math.nan, dtype=value.dtype, device=value.device)
            full[runs] = value
            record[key] = full.tolist()
        self.history.append(record)
        return taken
