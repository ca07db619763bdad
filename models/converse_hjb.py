"""Nonlinear plants of any dimension whose optimal value is known: the converse-HJB construction.

Choose the value ``V*(x) = x^T P x``, the cost weights ``Q``, ``R`` and a
state-dependent input gain ``g(x) = s(x) B0`` with ``s(x) = cos(2 x1) + 2``;
then solve the HJB equation for the drift. With ``A = P^-1 (S - Q/2)`` for a
skew-symmetric ``S`` (so ``A^T P + P A = -Q``), the drift

    ``F(x) = A x + 1/2 g(x) R^-1 g(x)^T P x = A x + C^T f(x)``,
    ``f(x) = s(x)^2 x``,  ``C^T = 1/2 B0 R^-1 B0^T P``

makes ``V*`` optimal for ``x' = F(x) + g(x) u`` and the cost (2):
``grad V* F + x^T Q x - 1/4 grad V* g R^-1 g^T grad V*^T
= 2 x^T P A x + x^T Q x = 0``, with ``u* = -R^-1 g(x)^T P x``. For ``n = 2``,
suitable ``P``, ``Q``, ``S``, ``B0`` it is the regulator of Vamvoudakis and
Lewis (2010) (``models.vl2010``). ``A`` is known to the controller, ``C``
is identified with the regressor ``f``, and the critic's exact weights are
``x^T P x`` in the quadratic basis.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from torchadp.bases import Custom, Polynomial

from .linear import quadratic_weights


def _s(x):
    return torch.cos(2 * x[:, 0]) + 2


@dataclass(frozen=True)
class ConverseHJBPlant:
    """One instance; arrays in numpy, the plant's functions in torch (dtype of their input)."""

    A: np.ndarray   # (n, n) known, Hurwitz
    B0: np.ndarray  # (n, m): g(x) = s(x) B0
    C: np.ndarray   # (n, n): the unknown part C^T f(x)
    P: np.ndarray   # (n, n): V*(x) = x^T P x
    Q: np.ndarray
    R: np.ndarray

    @property
    def n(self) -> int:
        return self.A.shape[0]

    @property
    def m(self) -> int:
        return self.B0.shape[1]

    def input_gain(self):
        """``g: (B, n) -> (B, n, m)``, ``g(x) = (cos(2 x1) + 2) B0``."""
        B0 = torch.tensor(self.B0)

        def g(x):
            return _s(x)[:, None, None] * B0.to(x)
        return g

    def dynamics(self):
        """The true plant ``(B, n), (B, m) -> (B, n)``."""
        # row-vector forms: x A^T, f(x) C (C^T f as a row), u B0^T
        At, C, B0t = torch.tensor(self.A.T), torch.tensor(self.C), torch.tensor(self.B0.T)

        def dynamics(x, u):
            s = _s(x)[:, None]
            return x @ At.to(x) + (s * s * x) @ C.to(x) + s * (u @ B0t.to(x))
        return dynamics

    def regressor(self) -> Custom:
        """``f(x) = (cos(2 x1) + 2)^2 x``."""
        return Custom(lambda x: _s(x)[:, None] ** 2 * x, n_inputs=self.n,
                      names=[f"(cos(2 x1) + 2)^2 x{i + 1}" for i in range(self.n)])

    def critic_basis(self) -> Polynomial:
        return Polynomial(self.n, degree=2, min_degree=2)

    def critic_weights(self) -> torch.Tensor:
        """``W*``: ``x^T P x`` in :meth:`critic_basis`."""
        return quadratic_weights(self.P)

    def value(self, x: torch.Tensor) -> torch.Tensor:
        """``V*(x) = x^T P x``, ``(B,)``."""
        return ((x @ torch.tensor(self.P).to(x)) * x).sum(-1)

    def optimal_control(self, x: torch.Tensor) -> torch.Tensor:
        """``u* = -R^-1 g(x)^T P x``, ``(B, m)``."""
        K = torch.tensor(np.linalg.solve(self.R, self.B0.T @ self.P)).to(x)
        return -_s(x)[:, None] * (x @ K.T)


def seeded(n: int, m: int | None = None, seed: int = 0) -> ConverseHJBPlant:
    """A random instance: ``P = I + 0.3 M M^T / n``, ``Q = I``, ``R = I``, ``S``, ``B0`` seeded.

    ``B0 = I[:, :m] + 0.2 N[:, :m]`` (``m`` defaults to ``n``) and ``S`` the
    skew part of a normal matrix, scaled as the linear plants' (``sqrt(3/n)``).
    """
    if isinstance(n, bool) or not isinstance(n, int) or n < 2:
        raise ValueError(f"n must be an integer >= 2, got {n!r}")
    m = n if m is None else m
    if isinstance(m, bool) or not isinstance(m, int) or not 1 <= m <= n:
        raise ValueError(f"m must be an integer in [1, n = {n}], got {m!r}")
    rng = np.random.default_rng(seed)
    M, N, K = (rng.standard_normal((n, n)) * np.sqrt(3.0 / n) for _ in range(3))
    P = np.eye(n) + 0.3 * M @ M.T / n
    Q, R = np.eye(n), np.eye(m)
    S = 0.5 * (K - K.T)
    A = np.linalg.solve(P, S - 0.5 * Q)
    B0 = np.eye(n)[:, :m] + 0.2 * N[:, :m]
    C = (0.5 * B0 @ np.linalg.solve(R, B0.T) @ P).T
    return ConverseHJBPlant(A, B0, C, P, Q, R)
