"""The example of Na & Herrmann (2014), Section V: plant (42) and its truths.

Plant (42)::

    x1' = -x1 + x2
    x2' = -0.5 x1 - 0.5 x2 (1 - (cos(2 x1) + 2)^2) + cos(2 x1) + 2 u

written as ``x' = A x + B u + C^T f(x)`` with the known ``A``, ``B`` below,
the regressor ``f(x) = [x2, x2 (cos(2 x1) + 2)^2, cos(2 x1)]`` and the true
``C^T = [[0, 0, 0], [-0.5, 0.5, 1]]``. Cost (2) with ``Q = I``, ``R = 1``;
critic basis ``Phi(e) = [e1^2, e1 e2, e2^2]`` with the optimal weights
``W* = [0.5, 0, 1]`` of (44) (``V*(e) = 0.5 e1^2 + e2^2``, ``ue* = -2 e2``).
Reference ``xd = [sin t, cos t + sin t]``.
"""

from __future__ import annotations

import torch

from torchadp.bases import Custom, Polynomial

A = [[-1.0, 1.0], [-0.5, 0.0]]
B = [[0.0], [2.0]]
C_TRUE = [[0.0, -0.5], [0.0, 0.5], [0.0, 1.0]]  # C (p x n); the paper prints C^T
W_STAR = [0.5, 0.0, 1.0]
Q = [[1.0, 0.0], [0.0, 1.0]]
R = [[1.0]]


def dynamics(x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """True plant (42): ``(B, 2), (B, 1) -> (B, 2)``."""
    x1, x2 = x.unbind(-1)
    c = torch.cos(2 * x1)
    s = c + 2
    # x2' = -0.5 x1 + 0.5 x2 ((cos 2x1 + 2)^2 - 1) + cos 2x1 + 2 u, in few tensor operations
    dx2 = torch.addcmul(c - 0.5 * x1 + 2 * u[:, 0], x2, s * s - 1, value=0.5)
    return torch.stack([x2 - x1, dx2], dim=-1)


def _f(x):
    c = torch.cos(2 * x[:, 0])
    return torch.stack([x[:, 1], x[:, 1] * (c + 2) ** 2, c], dim=-1)


def regressor() -> Custom:
    """The identifier regressor ``f(x) = [x2, x2 (cos(2 x1) + 2)^2, cos(2 x1)]``."""
    return Custom(_f, n_inputs=2, names=["x2", "x2 (cos(2 x1) + 2)^2", "cos(2 x1)"])


def critic_basis() -> Polynomial:
    """The critic basis ``Phi(e) = [e1^2, e1 e2, e2^2]``."""
    return Polynomial(2, degree=2, min_degree=2)


def reference(t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``xd = [sin t, cos t + sin t]`` and its derivative, each ``(K, 2)`` for ``t (K,)``."""
    s, c = torch.sin(t), torch.cos(t)
    return torch.stack([s, c + s], -1), torch.stack([c, c - s], -1)


def value(e: torch.Tensor) -> torch.Tensor:
    """The optimal value (44), ``V*(e) = 0.5 e1^2 + e2^2``, shape ``(B,)``."""
    return 0.5 * e[:, 0] ** 2 + e[:, 1] ** 2
