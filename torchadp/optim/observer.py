"""The observer-based gradient identifier, driven by the state prediction error: a baseline."""

from __future__ import annotations

import functools

import torch

from ..compile import small
from ..utils.validation import positive_float
from .base import AdaptiveLaw, positive_gain, where_update


class ObserverGradient(AdaptiveLaw):
    r"""Identifier law driven by the state prediction error of an observer.

    .. math::
        \hat x' = A\hat x + B u + \hat C^T f(x) + K (x - \hat x),
        \qquad \hat C' = \Gamma\, f(x)\,(x - \hat x)^T,

    the classic output-error (series-parallel observer) law of adaptive
    identification, the one the paper's parameter-estimation-error law is
    meant to avoid: ``C_hat`` moves only while the observer's prediction is
    wrong, and its error ``x - x_hat`` lags ``C - C_hat`` through the
    observer's dynamics ``A - K I``. For the identifier's estimate
    ``C_hat (B, p, n)``; it keeps the observer state ``x_hat`` (started at the
    first measurement) and takes, from an :class:`~torchadp.Identifier`, the
    sample ``phi = f(x)``, ``y = [x; B u]`` (:meth:`identifier_sample`, with
    ``g(x) u`` for a state-dependent input gain), not the filtered regression.

    **Discretisation.** Over a sample interval ``x`` and ``f(x)`` are linear
    between their samples and ``B u`` is the held control's: the observer is
    stepped by the trapezoidal rule (A-stable) with ``C_hat`` at the
    interval's start, then ``C_hat`` by the trapezoidal rule of its law.

    Parameters
    ----------
    params : iterable
        One tensor, the estimate ``C_hat (B, p, n)``.
    gain : float or sequence of B floats
        ``Gamma > 0`` (one for all runs or one per run).
    A : array-like (n, n)
        The known linear part (the identifier's ``A``).
    observer_gain : float, default 10.0
        ``K > 0``; ``A - K I`` must be Hurwitz.
    """

    STATE = ("x_hat", "sample")

    def __init__(self, params, gain, A, observer_gain: float = 10.0):
        super().__init__(params, dict(gain=gain, observer_gain=observer_gain))
        theta = self.estimate
        if theta.ndim != 3:
            raise ValueError(f"the estimate must be C_hat of shape (B, p, n), got "
                             f"{tuple(theta.shape)}")
        n = theta.shape[2]
        A = torch.as_tensor(A, dtype=theta.dtype, device=theta.device)
        if A.shape != (n, n) or not torch.isfinite(A).all():
            raise ValueError(f"A must be a finite ({n}, {n}) matrix, got shape {tuple(A.shape)}")
        self._gain = positive_gain("gain", gain, theta)
        K = positive_float("observer_gain", observer_gain)
        M = A - K * torch.eye(n, dtype=A.dtype, device=A.device)
        if not bool((torch.linalg.eigvals(M).real < 0).all()):
            raise ValueError(f"observer_gain = {observer_gain!r} leaves A - K I unstable: "
                             f"choose K above the largest real part of A's eigenvalues")
        self.A, self.K, self._M = A, K, M
        self._steps = (None, None)

    def target_width(self) -> int:
        return 2 * self.estimate.shape[2]

    def identifier_sample(self, identifier, filters, u_held):
        """``(f(x), [x; B u])`` at the measurement ``x`` of ``filters``."""
        x, f_x = filters[0], filters[1]
        return f_x, torch.cat([x, identifier.input_effect(u_held, identifier.input_matrix(x))], -1)

    def initial_state(self, sample):
        p, n = self.estimate.shape[1:]
        return {"x_hat": sample[:, p:p + n].clone(), "sample": sample}

    def _interval(self, dt, unrolled):
        if self._steps[0] != dt:  # the trapezoidal rule's matrices, once per dt
            n = self._M.shape[0]
            eye = torch.eye(n, dtype=self._M.dtype, device=self._M.device)
            left = eye - 0.5 * dt * self._M
            E = torch.linalg.solve(left, eye + 0.5 * dt * self._M)
            F = torch.linalg.solve(left, eye) * dt
            self._steps = (dt, (E, F))
        return functools.partial(_interval, steps=self._steps[1], gain=self._gain, K=self.K,
                                 dt=dt, p=self.estimate.shape[1])

    def load_state_dict(self, state_dict):
        super().load_state_dict(state_dict)
        self._gain = positive_gain("gain", self.param_groups[0]["gain"], self.estimate)


def _interval(state, sample, theta, update=True, *, steps, gain, K, dt, p):
    E, F = steps
    n = theta.shape[2]
    f0, x0 = state["sample"][:, :p], state["sample"][:, p:p + n]
    f1, x1, bu = sample[:, :p], sample[:, p:p + n], sample[:, p + n:]
    x_hat0 = state["x_hat"]

    def drive(x, f):  # K x + B u + C_hat^T f(x), with C_hat at the interval's start
        return x * K + bu + small.matmul(f.unsqueeze(1), theta).squeeze(1)
    x_hat1 = small.linear(x_hat0, E) + small.linear((drive(x0, f0) + drive(x1, f1)) * 0.5, F)
    e0, e1 = x0 - x_hat0, x1 - x_hat1
    step = f0.unsqueeze(-1) * e0.unsqueeze(1) + f1.unsqueeze(-1) * e1.unsqueeze(1)
    new = theta + step * (gain * 0.5 * dt)
    return {"x_hat": x_hat1, "sample": sample}, where_update(update, new, theta)

