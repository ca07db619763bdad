"""The normalised gradient law of Vamvoudakis and Lewis (2010), a baseline for the critic."""

from __future__ import annotations

import functools

import torch

from .base import AdaptiveLaw, matrix, positive_gain, where_update


class NormalisedGradient(AdaptiveLaw):
    r"""Normalised gradient descent on the residual of ``y = theta^T phi``.

    .. math::
        \hat\theta' = -a \, \frac{\phi}{(1 + \phi^T\phi)^2} \, (\phi^T \hat\theta - y)^T,

    the critic tuning law of Vamvoudakis and Lewis (2010, Automatica 46(5)) with
    ``phi = sigma = Xi`` and ``y = -Theta`` (so the residual is the Bellman
    error ``Xi^T W_hat + Theta``): gradient descent on ``|residual|^2 / 2``
    normalised by ``(1 + phi^T phi)^2``. It keeps no memory of past samples,
    so it learns only along the current ``phi`` and needs persistent
    excitation to converge; it has no excitation matrix.

    **Discretisation.** Over a sample interval the sample is held at its mean
    (the average of its values at the interval's ends) and the law, linear in
    ``theta``, is solved exactly: the residual along ``phi`` decays by
    ``exp(-c |phi|^2 dt)``, ``c = a / (1 + |phi|^2)^2``, and nothing moves
    across ``phi``. Stable at every gain and step.

    Parameters
    ----------
    params : iterable
        One tensor, the estimate: ``(B, p, n)`` or ``(B, p)``.
    gain : float or sequence of B floats
        ``a > 0``, one for all runs or one per run (a gain sweep in one batch).
    """

    def __init__(self, params, gain):
        super().__init__(params, dict(gain=gain))
        self._gain = positive_gain("gain", gain, self.estimate)

    def _interval(self, dt, unrolled):
        return functools.partial(_interval, gain=self._gain, dt=dt, p=self.estimate.shape[1])

    def load_state_dict(self, state_dict):
        super().load_state_dict(state_dict)
        self._gain = positive_gain("gain", self.param_groups[0]["gain"], self.estimate)


def rank_one_relaxation(theta, phi, y, rate, dt):
    """Exact solution over ``dt`` of ``theta' = -rate phi (phi^T theta - y)^T``, ``phi``, ``y`` held.

    ``theta (B, p, q)``, ``phi (B, p)``, ``y (B, q)``, ``rate (B, 1, 1)``: the residual ``phi^T theta - y`` decays by
    ``exp(-rate |phi|^2 dt)``, with no motion across ``phi``.
    """
    phi = phi.unsqueeze(-1)  # (B, p, 1)
    q = (phi * phi).sum(1, keepdim=True)  # (B, 1, 1)
    residual = (phi * theta).sum(1, keepdim=True) - y.unsqueeze(1)  # (B, 1, q)
    # (1 - exp(-rate q dt)) / q, which tends to rate dt as q -> 0
    small = q * rate * dt < 1e-12
    q_safe = torch.where(small, torch.ones_like(q), q)
    factor = torch.where(small, rate * dt, -torch.expm1(-rate * q_safe * dt) / q_safe)
    return theta - phi * (factor * residual)


def _interval(state, sample, theta, update=True, *, gain, dt, p):
    mid = (state["sample"] + sample) * 0.5
    phi, y = mid[:, :p], mid[:, p:]
    q = (phi * phi).sum(-1)[:, None, None]
    rate = gain / (1 + q) ** 2
    new = rank_one_relaxation(matrix(theta), phi, y, rate, dt).view_as(theta)
    return {"sample": sample}, where_update(update, new, theta)
