"""Exact discretisation of the "integrated" regressor matrices (5), (34).

They are linear and time-invariant in their own state, ``z' = -r z + v(t)``
with ``r = ell``. Between two samples the input ``v`` is taken linear
(first-order hold), and the filter is then integrated exactly:

``z(t + h) = exp(-r h) z(t) + c0 v(t) + c1 v(t + h)``

with ``c1 = (1/r) (1 - (1 - exp(-r h)) / (r h))`` and
``c0 = (1 - exp(-r h)) / r - c1``: stable for any step and second-order
accurate in the input. (The identifier's filters (4) use held interval
means instead, see :class:`torchadp.Identifier`.)
"""

from __future__ import annotations

import math


def foh_coefficients(rate: float, dt: float) -> tuple[float, float, float]:
    """Coefficients ``(decay, c0, c1)`` of the exact first-order-hold step.

    Parameters
    ----------
    rate : float
        The filter's rate ``r > 0`` in ``z' = -r z + v``.
    dt : float
        The step ``h > 0``.

    Returns
    -------
    decay, c0, c1 : float
        ``z(t+h) = decay z(t) + c0 v(t) + c1 v(t+h)``.
    """
    if not (math.isfinite(rate) and rate > 0):
        raise ValueError(f"rate must be finite and > 0, got {rate!r}")
    if not (math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be finite and > 0, got {dt!r}")
    x = rate * dt
    g = -math.expm1(-x)  # 1 - exp(-x), accurate for small x
    # x - g = x^2/2 - x^3/6 + ..., computed by series where the difference cancels
    if x < 1e-2:
        x_minus_g = sum((-1) ** j * x**j / math.factorial(j) for j in range(2, 9))
    else:
        x_minus_g = x - g
    c1 = x_minus_g / (x * rate)
    c0 = g / rate - c1
    return math.exp(-x), c0, c1
