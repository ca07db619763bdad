"""Pendulums hanging in a row, neighbours coupled by springs, a motor on each.

``N`` pendulums, state ``x = [theta_1, omega_1, ..., theta_N, omega_N]``
(``n = 2 N``), inputs ``u (N,)``:

    ``theta_i' = omega_i``,
    ``omega_i' = -a sin(theta_i) - c omega_i + k (theta_{i-1} - 2 theta_i + theta_{i+1}) + b u_i``

with free ends (a missing neighbour's ``theta`` is the pendulum's own).
Known to the controller: ``theta_i' = omega_i`` (``A``) and the motor gains
(``B``); unknown: gravity ``a``, damping ``c`` and the springs ``k``, in the
velocity rows, which an identifier learns as ``C^T f(x)``, exactly with
:meth:`CoupledPendulums.regressor` (``[sin theta, theta, omega]``) or as a
whole with a generic basis (:meth:`CoupledPendulums.unknown_part`). Its
dynamics are known but its optimal value is not: the truths are the
dynamics and the reference.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.linalg
import torch

from torchadp.bases import Custom

from .linear import quadratic_weights


@dataclass(frozen=True)
class CoupledPendulums:
    """``pendulums`` in a row; ``a = g / L``, damping ``c``, spring ``k``, motor gain ``b``."""

    pendulums: int = 4
    a: float = 9.81
    c: float = 0.2
    k: float = 2.0
    b: float = 1.0

    @property
    def n(self) -> int:
        return 2 * self.pendulums

    @property
    def m(self) -> int:
        return self.pendulums

    @property
    def A(self) -> np.ndarray:
        """The known part: ``theta_i' = omega_i``."""
        A = np.zeros((self.n, self.n))
        A[0::2, 1::2] = np.eye(self.pendulums)
        return A

    @property
    def B(self) -> np.ndarray:
        B = np.zeros((self.n, self.m))
        B[1::2] = self.b * np.eye(self.pendulums)
        return B

    def _laplacian(self) -> np.ndarray:
        N = self.pendulums
        L = -2 * np.eye(N) + np.eye(N, k=1) + np.eye(N, k=-1)
        L[0, 0] = L[-1, -1] = -1.0  # free ends
        return L

    @property
    def C(self) -> np.ndarray:
        """``(3 N, n)``: the unknown part ``C^T [sin theta, theta, omega]``."""
        N = self.pendulums
        Ct = np.zeros((self.n, 3 * N))
        Ct[1::2, :N] = -self.a * np.eye(N)
        Ct[1::2, N:2 * N] = self.k * self._laplacian()
        Ct[1::2, 2 * N:] = -self.c * np.eye(N)
        return Ct.T

    @staticmethod
    def _f(x):
        theta, omega = x[:, 0::2], x[:, 1::2]
        return torch.cat([torch.sin(theta), theta, omega], dim=1)

    def regressor(self) -> Custom:
        N = self.pendulums
        names = ([f"sin(theta{i + 1})" for i in range(N)] + [f"theta{i + 1}" for i in range(N)]
                 + [f"omega{i + 1}" for i in range(N)])
        return Custom(self._f, n_inputs=self.n, names=names)

    def unknown_part(self, x: torch.Tensor) -> torch.Tensor:
        """``C^T f(x)``, ``(B, n)``: gravity, springs and damping."""
        return self._f(x) @ torch.tensor(self.C).to(x)

    def dynamics(self):
        """The true plant ``(B, n), (B, m) -> (B, n)``."""
        At, C, Bt = (torch.tensor(M) for M in (self.A.T, self.C, self.B.T))

        def dynamics(x, u):
            return x @ At.to(x) + self._f(x) @ C.to(x) + u @ Bt.to(x)
        return dynamics

    def linearised(self, a_guess: float | None = None, k_guess: float = 0.0,
                   c_guess: float = 0.0) -> np.ndarray:
        """``A + C_lin^T`` of the plant about rest, with guessed ``a``, ``k``, ``c``."""
        guess = CoupledPendulums(self.pendulums, self.a if a_guess is None else a_guess,
                                 c_guess, k_guess, self.b)
        return self.A + _linear_part(guess.C.T, self.pendulums)

    def lqr_weights(self, Q=None, R=None, **guess) -> torch.Tensor:
        """Critic weights ``W(0)`` in the quadratic basis: the LQR of :meth:`linearised`."""
        Q = np.eye(self.n) if Q is None else Q
        R = np.eye(self.m) if R is None else R
        P = scipy.linalg.solve_continuous_are(self.linearised(**guess), self.B, Q, R)
        return quadratic_weights(P)


def _linear_part(Ct, N):
    """The linearisation of ``C^T f`` at rest: ``sin(theta) ~ theta``."""
    n = 2 * N
    J = np.zeros((3 * N, n))  # d f / d x at 0
    J[:N, 0::2] = np.eye(N)
    J[N:2 * N, 0::2] = np.eye(N)
    J[2 * N:, 1::2] = np.eye(N)
    return Ct @ J


def swinging_reference(pendulums: int, amplitude: float = 0.4, frequency: float = 1.0,
                       dtype=torch.float64):
    """Each pendulum swings ``amplitude sin(w t + 2 pi i / N)``; ``(xd, xd')`` of ``t (K,)``."""
    phase = 2 * math.pi * torch.arange(pendulums, dtype=dtype) / pendulums
    w = float(frequency)

    def reference(t):
        arg = t.to(dtype)[:, None] * w + phase
        theta, omega = amplitude * torch.sin(arg), amplitude * w * torch.cos(arg)
        alpha = -w * w * theta
        xd = torch.stack([theta, omega], dim=-1).flatten(1)
        return xd, torch.stack([omega, alpha], dim=-1).flatten(1)
    return reference
