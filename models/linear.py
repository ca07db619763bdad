"""Linear plants of any dimension, with the exact optimal critic from the Riccati equation.

``x' = A x + B u + C^T x``: ``A``, ``B`` known, ``C`` unknown (the identifier's
regressor is the state itself, ``f(x) = x``). For the tracking error the
identified error dynamics are exact once ``C_hat = C``, and the optimal value
of the cost (2) is ``V*(e) = e^T P e`` with ``P`` the solution of the
continuous algebraic Riccati equation of ``(A + C^T, B, Q, R)``. In the
quadratic critic basis ``Polynomial(n, 2, min_degree=2)`` (monomials
``e_i e_j``, ``i <= j``) that is ``W* = [P_ii or 2 P_ij]``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.linalg
import torch

from torchadp.bases import Polynomial


@dataclass(frozen=True)
class LinearPlant:
    """One instance: ``A``, ``B``, ``C`` (``(n, n)``, ``(n, m)``, ``(n, n)``) and the cost."""

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray  # C (p x n, p = n): the plant's unknown part is C^T x
    Q: np.ndarray
    R: np.ndarray

    @property
    def n(self) -> int:
        return self.A.shape[0]

    @property
    def m(self) -> int:
        return self.B.shape[1]

    def dynamics(self, dtype=torch.float64, device=None):
        """The true plant ``(B, n), (B, m) -> (B, n)`` as a function."""
        # transposed once: a fresh .mT view per call would give a compiled loop aliased inputs
        Mt = torch.tensor((self.A + self.C.T).T, dtype=dtype, device=device)
        Bt = torch.tensor(self.B.T, dtype=dtype, device=device)

        def dynamics(x, u):
            return x @ Mt + u @ Bt
        return dynamics

    def riccati(self) -> np.ndarray:
        """``P`` of ``V*(e) = e^T P e``: the CARE of ``(A + C^T, B, Q, R)``."""
        return scipy.linalg.solve_continuous_are(self.A + self.C.T, self.B, self.Q, self.R)

    def critic_weights(self) -> torch.Tensor:
        """``W*`` in :func:`critic_basis`: ``P_ii`` for ``e_i^2``, ``2 P_ij`` for ``e_i e_j``."""
        return quadratic_weights(self.riccati())

    def policy_regret(self, W, B_hat=None) -> float:
        """``tr(P_W) / tr(P*) - 1`` of the critic weights ``W (l,)``; inf if their policy is unstable.

        The policy ``ue = -1/2 R^-1 B^T grad V(e) = -R^-1 B^T M e`` of
        ``V = e^T M e`` (``M`` from ``W``) on the error dynamics ``e' = (A +
        C^T) e + B ue`` costs ``e0^T P_W e0`` from ``e0``, with ``P_W`` from the
        Lyapunov equation of the closed loop; ``tr(P_W)`` is its mean over
        starts in every direction (``e0`` uniform on a sphere), ``tr(P*)`` the
        Riccati policy's. ``B_hat (n, m)``: the input matrix the controller
        believes in (a learnt or a nominal one), in the policy's ``B^T``; the
        plant's own ``B`` still moves the state.
        """
        n = self.n
        W = np.asarray(W, dtype=float)
        iu = np.triu_indices(n)
        M = np.zeros((n, n))
        M[iu] = W
        M = (M + M.T) / 2  # the off-diagonal weight 2 M_ij splits in two
        B_hat = self.B if B_hat is None else np.asarray(B_hat, dtype=float)
        K = np.linalg.solve(self.R, B_hat.T @ M)
        closed = self.A + self.C.T - self.B @ K
        if np.linalg.eigvals(closed).real.max() >= 0:
            return math.inf
        P_W = scipy.linalg.solve_continuous_lyapunov(closed.T, -(self.Q + K.T @ self.R @ K))
        return float(np.trace(P_W) / np.trace(self.riccati()) - 1)

    def regressor(self) -> Polynomial:
        """The identifier regressor ``f(x) = x``."""
        return Polynomial(self.n, degree=1)

    def critic_basis(self) -> Polynomial:
        """``Phi(e)``: the ``n (n + 1) / 2`` monomials ``e_i e_j``, ``i <= j``."""
        return Polynomial(self.n, degree=2, min_degree=2)


def quadratic_weights(P) -> torch.Tensor:
    """The weights of ``e^T P e`` in ``Polynomial(n, 2, min_degree=2)``, shape ``(n(n+1)/2,)``."""
    P = np.asarray(P)
    n = P.shape[0]
    return torch.tensor([P[i, j] * (1.0 if i == j else 2.0) for i in range(n)
                         for j in range(i, n)])


def seeded(n: int, m: int | None = None, seed: int = 0) -> LinearPlant:
    """A random instance: ``A = -I + 0.3 N``, ``B = I[:, :m] + 0.2 N[:, :m]``, ``C^T = 0.5 N``.

    ``N`` is a standard normal ``(n, n)`` matrix from ``seed``, scaled by
    ``sqrt(3 / n)`` so its spread is that of ``n = 3`` at every size (at
    ``n = 3`` it is the plain normal matrix). ``m`` defaults to ``n``;
    ``Q = I``, ``R = I``. The pair ``(A + C^T, B)`` is checked to be
    controllable (a new draw is made from the next seed otherwise, rare).
    """
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"n must be a positive integer, got {n!r}")
    m = n if m is None else m
    if isinstance(m, bool) or not isinstance(m, int) or not 1 <= m <= n:
        raise ValueError(f"m must be an integer in [1, n = {n}], got {m!r}")
    for attempt in range(100):
        rng = np.random.default_rng(seed + attempt)
        N = rng.standard_normal((n, n)) * math.sqrt(3.0 / n)
        A = -np.eye(n) + 0.3 * N
        B = np.eye(n)[:, :m] + 0.2 * N[:, :m]
        C = (0.5 * N).T
        ctrb = np.hstack([np.linalg.matrix_power(A + C.T, k) @ B for k in range(n)])
        if np.linalg.matrix_rank(ctrb) == n:
            return LinearPlant(A, B, C, np.eye(n), np.eye(m))
    raise RuntimeError(f"no controllable instance for n = {n}, m = {m} near seed {seed}")


def sinusoidal_reference(n: int, amplitude: float = 0.5, dtype=torch.float64):
    """``xd_i = amplitude sin(w_i t + i)`` with ``w_i = 1 + 0.37 i``, and its derivative."""
    w = 1.0 + 0.37 * torch.arange(n, dtype=dtype)
    phase = torch.arange(n, dtype=dtype)

    def reference(t):
        arg = t.to(dtype)[:, None] * w + phase
        return amplitude * torch.sin(arg), amplitude * w * torch.cos(arg)
    return reference
