"""Recursive least squares with bounded-gain forgetting, a baseline for identifier and critic."""

from __future__ import annotations

import functools

import torch

from ..compile import small
from .base import AdaptiveLaw, matrix, positive_gain, where_update


class RecursiveLeastSquares(AdaptiveLaw):
    r"""Normalised recursive least squares for ``y = theta^T phi``, with a bounded covariance.

    .. math::
        \hat\theta' = -\eta\,\frac{\Gamma\phi\,(\phi^T\hat\theta - y)^T}{1 + \nu\,\phi^T\Gamma\phi},
        \qquad
        \Gamma' = \beta\,\Gamma - \eta\,\frac{\Gamma\phi\phi^T\Gamma}{1 + \nu\,\phi^T\Gamma\phi},
        \qquad \beta = \beta_0\,\max(0,\ 1 - \operatorname{tr}\Gamma / \kappa_0),

    the critic law of the actor-critic-identifier of Bhasin et al. (2013,
    Automatica 49(1)), there with ``phi = omega``, ``y = -r`` (the Bellman
    error is ``phi^T theta - y``). The forgetting factor ``beta`` falls to zero
    as the covariance's trace reaches the bound ``kappa0`` (the bounded-gain
    forgetting of Ioannou and Sun, *Robust Adaptive Control*, 1996), so ``Gamma`` neither
    winds up without excitation nor collapses with it: ``tr Gamma <= kappa0``.
    :meth:`restart` (and the online loop's gate) resets the covariance to
    ``Gamma(0)`` (covariance resetting).

    **Discretisation.** In information form ``Gamma^-1`` obeys
    ``(Gamma^-1)' = -beta Gamma^-1 + eta phi phi^T / (1 + nu phi^T Gamma phi)``: over
    a sample interval (sample held at its mean, ``beta`` and the normalisation
    at the interval's start) it is decayed exactly and the rank-one term added,
    which Sherman-Morrison turns into an ``O(p^2)`` update of ``Gamma``; the
    estimate then moves by ``-eta dt Gamma_new phi r^T / (1 + nu phi^T Gamma phi)``
    with the residual ``r`` before the step. That is the discrete recursive
    least-squares update: ``Gamma_new^-1 theta_new`` is the decayed
    ``Gamma^-1 theta`` plus the sample's ``eta dt phi y^T / (...)``, so without
    forgetting ``theta`` is exactly the weighted least-squares estimate of the
    samples seen (and the residual along ``phi`` shrinks by a factor in
    ``(0, 1)``: stable at every gain and step). The law has
    no excitation matrix of its own (:meth:`excitation` is None).

    Parameters
    ----------
    params : iterable
        One tensor, the estimate: ``(B, p, n)`` or ``(B, p)``.
    gain : float or sequence of B floats
        ``gamma0 > 0``: ``Gamma(0) = gamma0 I`` (one for all runs or one per run).
    rate : float or sequence of B floats, default 1.0
        ``eta > 0``.
    forgetting : float, default 1.0
        ``beta0 >= 0``, the forgetting rate while the covariance is small.
    bound : float or sequence of B floats, optional
        ``kappa0``, the bound on ``tr Gamma``; default ``10 p gamma0`` (ten times
        its start).
    normalisation : float, default 1.0
        ``nu >= 0``.
    """

    STATE = ("covariance", "sample")

    def __init__(self, params, gain, rate: float = 1.0, forgetting: float = 1.0,
                 bound: float | None = None, normalisation: float = 1.0):
        super().__init__(params, dict(gain=gain, rate=rate, forgetting=forgetting, bound=bound,
                                      normalisation=normalisation))
        self._checked()

    def _checked(self):
        group = self.param_groups[0]
        theta = self.estimate
        self._gain = positive_gain("gain", group["gain"], theta)
        self._rate = positive_gain("rate", group["rate"], theta)
        for name in ("forgetting", "normalisation"):
            value = group[name]
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not (
                    0 <= value < float("inf")):
                raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
        p = theta.shape[1]
        start = self._gain * p  # tr Gamma(0), float or (B, 1, 1)
        if group["bound"] is None:
            self._bound = start * 10
        else:
            self._bound = positive_gain("bound", group["bound"], theta)
            if bool(torch.as_tensor(self._bound <= start).any()):
                raise ValueError(f"bound must exceed tr Gamma(0) = p * gain, got "
                                 f"{group['bound']!r}")

    def initial_state(self, sample):
        B, p = self.estimate.shape[:2]
        eye = torch.eye(p, dtype=sample.dtype, device=sample.device).expand(B, p, p)
        return {"covariance": eye * self._gain, "sample": sample}

    def restart_state(self, state, runs):
        """The covariance of the runs in ``runs`` back to ``Gamma(0)`` (covariance resetting)."""
        fresh = self.initial_state(state["sample"])["covariance"]
        return {**state, "covariance": torch.where(runs[:, None, None], fresh,
                                                   state["covariance"])}

    def _interval(self, dt, unrolled):
        group = self.param_groups[0]
        return functools.partial(_interval, dt=dt, p=self.estimate.shape[1], rate=self._rate,
                                 forgetting=group["forgetting"], bound=self._bound,
                                 normalisation=group["normalisation"])

    def load_state_dict(self, state_dict):
        super().load_state_dict(state_dict)
        self._checked()


def _interval(state, sample, theta, update=True, *, dt, p, rate, forgetting, bound,
              normalisation):
    mid = (state["sample"] + sample) * 0.5
    phi, y = mid[:, :p].unsqueeze(-1), mid[:, p:].unsqueeze(1)  # (B, p, 1), (B, 1, q)
    G0 = state["covariance"]
    eye = torch.eye(p, dtype=G0.dtype, device=G0.device)
    trace = (G0 * eye).sum((-2, -1), keepdim=True)
    beta = forgetting * (1 - trace / bound).clamp(min=0)
    Ga = G0 * torch.exp(beta * dt)  # the information matrix decayed exactly
    c = rate / (1 + normalisation * (phi * small.matmul(G0, phi)).sum(1, keepdim=True))
    k = small.matmul(Ga, phi)  # (B, p, 1)
    s = (phi * k).sum(1, keepdim=True)
    G1 = Ga - small.matmul(k, k.mT) * (c * dt / (1 + c * dt * s))  # Sherman-Morrison
    g = k / (1 + c * dt * s)  # G1 phi
    theta_m = matrix(theta)
    residual = (phi * theta_m).sum(1, keepdim=True) - y  # (B, 1, q)
    new = (theta_m - g * (c * dt) * residual).view_as(theta)
    return {"covariance": G1, "sample": sample}, where_update(update, new, theta)
