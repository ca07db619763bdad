"""The nonlinear regulator of Vamvoudakis and Lewis (2010), Section 6.2: an exact optimal critic.

Plant (a converse-HJB example, the optimal value is known in closed form)::

    x1' = -x1 + x2
    x2' = -0.5 x1 - 0.5 x2 (1 - (cos(2 x1) + 2)^2) + (cos(2 x1) + 2) u

with ``Q = I``, ``R = 1``: ``V*(x) = 0.5 x1^2 + x2^2`` and
``u* = -(cos(2 x1) + 2) x2``, so ``W* = [0.5, 0, 1]`` in the critic basis
``[x1^2, x1 x2, x2^2]``. Written as ``x' = A x + g(x) u + C^T f(x)`` with
``f(x) = [x2 (cos(2 x1) + 2)^2]``, ``C^T = [0, 0.5]^T`` and the state-dependent
input gain ``g(x) = [0, cos(2 x1) + 2]^T``. The paper's (42) is this plant
with the input gain printed as a constant (``+ cos 2x1 + 2u``).
"""

from __future__ import annotations

import torch

from torchadp.bases import Custom, Polynomial

A = [[-1.0, 1.0], [-0.5, -0.5]]
C_TRUE = [[0.0, 0.5]]  # C (p x n)
W_STAR = [0.5, 0.0, 1.0]
Q = [[1.0, 0.0], [0.0, 1.0]]
R = [[1.0]]
X0 = [1.0, 1.0]
W0 = [1.0, 1.0, 1.0]


def input_gain(x: torch.Tensor) -> torch.Tensor:
    """``g(x) = [0, cos(2 x1) + 2]^T``, ``(B, 2) -> (B, 2, 1)``."""
    s = torch.cos(2 * x[:, 0]) + 2
    return torch.stack([torch.zeros_like(s), s], dim=-1).unsqueeze(-1)


def dynamics(x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """The true plant ``(B, 2), (B, 1) -> (B, 2)``."""
    x1, x2 = x.unbind(-1)
    s = torch.cos(2 * x1) + 2
    return torch.stack([x2 - x1, -0.5 * x1 - 0.5 * x2 * (1 - s * s) + s * u[:, 0]], dim=-1)


def _f(x):
    return (x[:, 1] * (torch.cos(2 * x[:, 0]) + 2) ** 2).unsqueeze(-1)


def regressor() -> Custom:
    """``f(x) = [x2 (cos(2 x1) + 2)^2]``."""
    return Custom(_f, n_inputs=2, names=["x2 (cos(2 x1) + 2)^2"])


def critic_basis() -> Polynomial:
    """``Phi(x) = [x1^2, x1 x2, x2^2]``."""
    return Polynomial(2, degree=2, min_degree=2)


def value(x: torch.Tensor) -> torch.Tensor:
    """``V*(x) = 0.5 x1^2 + x2^2``, shape ``(B,)``."""
    return 0.5 * x[:, 0] ** 2 + x[:, 1] ** 2


def optimal_control(x: torch.Tensor) -> torch.Tensor:
    """``u* = -(cos(2 x1) + 2) x2``, shape ``(B, 1)``."""
    return (-(torch.cos(2 * x[:, 0]) + 2) * x[:, 1]).unsqueeze(-1)


def reference(t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Regulation: ``xd = 0``, ``xd' = 0``, each ``(K, 2)``."""
    z = torch.zeros(len(t), 2, dtype=t.dtype)
    return z, z.clone()
