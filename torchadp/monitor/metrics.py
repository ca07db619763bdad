"""Figures of merit of a run, computed from a :class:`~torchadp.Trajectory` (batch-first).

Every function takes the recorded time grid ``t (K,)`` and a signal whose first
two dimensions are ``(K, B)``, and returns one value per run. Windows that
reach before the first sample are clipped to the samples there are, so a short
run gives figures over what it recorded instead of an error; a window with no
sample at all gives NaN (times: None).

Examples
--------
>>> import torch
>>> t = torch.linspace(0, 4, 401)
>>> err = torch.exp(-t)[:, None]                    # one run, (K, B) = (401, 1)
>>> settling_time(t, err, 0.05)                     # exp(-t) < 0.05 from t = ln 20
[3.0]
>>> e = torch.tensor([3.0, 4.0]).expand(401, 1, 2)  # |e| = 5 throughout
>>> rms_last(t, e, 5.0)                             # the run is shorter: all of it
tensor([5.])
"""

from __future__ import annotations

import math

import torch

__all__ = ["relative_error", "settling_time", "time_to_reach", "rms_last", "min_after",
           "tracking_cost"]


def _check(t, signal, name):
    if t.ndim != 1 or signal.ndim < 2 or signal.shape[0] != t.shape[0]:
        raise ValueError(f"{name} must be (K, B, ...) on a time grid t of shape (K,), got "
                         f"t {tuple(t.shape)} and {name} {tuple(signal.shape)}")


def relative_error(estimate: torch.Tensor, truth) -> torch.Tensor:
    """``||estimate - truth||_F / ||truth||_F`` per sample and run, shape ``(K, B)``.

    ``estimate`` is ``(K, B, *shape)`` (e.g. ``Trajectory.C_hat``), ``truth``
    has ``shape`` (or broadcasts to it).
    """
    truth = torch.as_tensor(truth, dtype=estimate.dtype, device=estimate.device)
    scale = truth.norm()
    if not scale > 0:
        raise ValueError("truth must be non-zero for a relative error")
    return (estimate - truth).flatten(2).norm(dim=-1) / scale


def _last_above(error, threshold):
    above = error >= threshold  # NaN compares False: a NaN sample is not counted as settled
    above = above | torch.isnan(error)
    index = torch.arange(error.shape[0], device=error.device)[:, None]
    return torch.where(above.any(0), (above * index).max(0).values,
                       torch.full_like(above[0], -1, dtype=torch.long))


def settling_time(t: torch.Tensor, error: torch.Tensor, threshold: float) -> list:
    """The first recorded time after which ``error (K, B)`` stays below ``threshold``.

    One entry per run; None where the error is at or above it at the last
    sample (it never settles within the run).
    """
    _check(t, error, "error")
    return [float(t[i + 1]) if i + 1 < len(t) else None
            for i in _last_above(error, threshold).tolist()]


def time_to_reach(t: torch.Tensor, error: torch.Tensor, threshold: float) -> list:
    """The first recorded time at which ``error (K, B)`` is below ``threshold`` (None: never)."""
    _check(t, error, "error")
    below = error < threshold
    first = below.to(torch.int8).argmax(0)
    return [float(t[i]) if ok else None for i, ok in zip(first.tolist(), below.any(0).tolist())]


def _window(t, seconds):
    if not (isinstance(seconds, (int, float)) and math.isfinite(seconds) and seconds > 0):
        raise ValueError(f"window must be a finite number of seconds > 0, got {seconds!r}")
    return t >= t[-1] - seconds - 1e-9


def rms_last(t: torch.Tensor, signal: torch.Tensor, seconds: float) -> torch.Tensor:
    """Root mean square of ``||signal||`` over the last ``seconds`` (all samples if shorter).

    ``signal`` is ``(K, B, n)`` (e.g. ``Trajectory.e``); returns ``(B,)``.
    """
    _check(t, signal, "signal")
    return signal[_window(t, seconds)].pow(2).flatten(2).sum(-1).mean(0).sqrt()


def min_after(t: torch.Tensor, series: torch.Tensor, start: float) -> torch.Tensor:
    """The smallest value of ``series (K, B)`` from time ``start`` on, ``(B,)``; NaN if none."""
    _check(t, series, "series")
    after = t >= start - 1e-9
    if not after.any():
        return series.new_full(series.shape[1:], math.nan)
    return series[after].min(0).values


def tracking_cost(t: torch.Tensor, e: torch.Tensor, u: torch.Tensor, Q, R) -> torch.Tensor:
    """``int (e^T Q e + u^T R u) dt`` over the recorded grid (trapezoidal rule), ``(B,)``.

    ``e (K, B, n)``, ``u (K, B, m)``; ``Q (n, n)``, ``R (m, m)``. With the
    applied control ``u = us + ue`` this includes the feed-forward that any
    tracking controller needs; pass ``ue`` for the feedback's share alone.
    """
    _check(t, e, "e")
    _check(t, u, "u")
    Q = torch.as_tensor(Q, dtype=e.dtype, device=e.device)
    R = torch.as_tensor(R, dtype=u.dtype, device=u.device)
    rate = ((e @ Q) * e).sum(-1) + ((u @ R) * u).sum(-1)  # (K, B)
    if t.shape[0] < 2:
        return rate.new_zeros(rate.shape[1:])
    return torch.trapezoid(rate, t.to(rate.dtype), dim=0)
