"""Nonlinear plants of any dimension whose optimal value is known: the converse-HJB construction.

Choose the value ``V*(x) = x^T P x``, the cost weights ``Q``, ``R`` and an
input gain ``g(x)``; then solve the HJB equation for the drift. For any
skew-symmetric ``S(x)`` (``x^T S(x) x = 0``), ``A(x) = P^-1 (S(x) - Q/2)``
has ``2 x^T P A(x) x = -x^T Q x``, and the drift

    ``F(x) = A(x) x + 1/2 g(x) R^-1 g(x)^T P x``

makes ``V*`` optimal for ``x' = F(x) + g(x) u`` and the cost (2):
``grad V* F + x^T Q x - 1/4 grad V* g R^-1 g^T grad V*^T = 0``, with
``u* = -R^-1 g(x)^T P x`` (and ``V*`` decreasing along the closed loop, so
it is the value, not just a solution). Two families, both seeded at any ``n``
(:func:`seeded`):

* ``input_gain='state'``: ``S`` constant, ``g(x) = s(x) B0`` with
  ``s(x) = cos(2 x1) + 2``. The drift is ``A x + C^T f(x)``, ``f(x) = s(x)^2 x``,
  ``C^T = 1/2 B0 R^-1 B0^T P``. For ``n = 2``, suitable ``P``, ``Q``, ``S``,
  ``B0`` it is the regulator of Vamvoudakis and Lewis (2010) (``models.vl2010``);
* ``input_gain='constant'``: ``g = B0`` and ``S(x) = S0 + sum_k sin(x_k) K_k``
  (``K_k`` skew, seeded). The drift is ``A x + C^T f(x)`` with the linear
  ``A = P^-1 (S0 - Q/2) + 1/2 B0 R^-1 B0^T P`` and
  ``f(x) = [sin(x_k) x_j]_{k, j}`` (``n^2`` features),
  ``C^T[:, k n + j] = (P^-1 K_k)[:, j]``. The optimal policy is linear,
  ``u* = -R^-1 B0^T P x``; the plant is not.

``A`` is known to the controller, ``C`` is identified with the regressor
``f`` (:meth:`ConverseHJBPlant.regressor`, the exact one; a generic basis in
its place learns ``C^T f`` as a whole: :meth:`ConverseHJBPlant.unknown_part`),
and the critic's exact weights are ``x^T P x`` in the quadratic basis.
:meth:`ConverseHJBPlant.policy_regret` measures a critic's policy against
``V*`` on the true plant.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from torchadp.bases import Custom, Polynomial

from .linear import quadratic_weights

INPUT_GAINS = ("state", "constant")


def _s(x):
    return torch.cos(2 * x[:, 0]) + 2


@dataclass(frozen=True)
class ConverseHJBPlant:
    """One instance; arrays in numpy, the plant's functions in torch (dtype of their input)."""

    A: np.ndarray   # (n, n) known
    B0: np.ndarray  # (n, m): g(x) = s(x) B0, or B0
    C: np.ndarray   # (p, n): the unknown part C^T f(x)
    P: np.ndarray   # (n, n): V*(x) = x^T P x
    Q: np.ndarray
    R: np.ndarray
    input_gain_kind: str = "state"

    @property
    def n(self) -> int:
        return self.A.shape[0]

    @property
    def m(self) -> int:
        return self.B0.shape[1]

    def _scale(self, x):  # s(x) of g(x) = s(x) B0, (B, 1)
        return _s(x)[:, None] if self.input_gain_kind == "state" else x.new_ones(len(x), 1)

    def _f(self, x):
        if self.input_gain_kind == "state":
            return _s(x)[:, None] ** 2 * x
        return (torch.sin(x)[:, :, None] * x[:, None, :]).flatten(1)

    def input_gain(self):
        """``g``: for ``'state'`` the function ``(B, n) -> (B, n, m)``, ``g(x) = s(x) B0``;
        for ``'constant'`` the matrix ``B0`` (a tensor)."""
        B0 = torch.tensor(self.B0)
        if self.input_gain_kind == "constant":
            return B0

        def g(x):
            return _s(x)[:, None, None] * B0.to(x)
        return g

    def dynamics(self):
        """The true plant ``(B, n), (B, m) -> (B, n)``."""
        # row-vector forms: x A^T, f(x) C (C^T f as a row), u B0^T
        At, C, B0t = torch.tensor(self.A.T), torch.tensor(self.C), torch.tensor(self.B0.T)

        def dynamics(x, u):
            return x @ At.to(x) + self._f(x) @ C.to(x) + self._scale(x) * (u @ B0t.to(x))
        return dynamics

    def unknown_part(self, x: torch.Tensor) -> torch.Tensor:
        """``C^T f(x)``, ``(B, n)``: what an identifier learns, whatever its regressor."""
        return self._f(x) @ torch.tensor(self.C).to(x)

    def regressor(self) -> Custom:
        """The exact ``f``: ``(cos(2 x1) + 2)^2 x``, or ``[sin(x_k) x_j]``."""
        n = self.n
        if self.input_gain_kind == "state":
            names = [f"(cos(2 x1) + 2)^2 x{i + 1}" for i in range(n)]
        else:
            names = [f"sin(x{k + 1}) x{j + 1}" for k in range(n) for j in range(n)]
        return Custom(self._f, n_inputs=n, names=names)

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
        return -self._scale(x) * (x @ K.T)

    def policy_regret(self, W, basis=None, starts=None, T: float = 10.0,
                      dt: float = 1e-2):
        """``sum J(W) / sum V*(x0) - 1`` over ``starts``: the critic policy's excess cost.

        The policy of weights ``W (l,)`` in ``basis`` (default
        :meth:`critic_basis`), ``u = -1/2 R^-1 g(x)^T grad Phi(x)^T W``, runs
        on the true plant from each start (RK4, step ``dt``) for ``T`` s;
        ``J = int_0^T x^T Q x + u^T R u dt + V*(x(T))``, the tail by ``V*``
        (so ``W*`` scores 0 up to the integration's error, whatever ``T``).
        ``starts (S, n)`` default: 64 seeded points on the sphere of radius
        0.5. ``inf`` where the closed loop blows up. ``W (k, l)``: the regrets of
        the ``k`` policies, a list, integrated together (one batch of ``k S`` starts).
        """
        basis = self.critic_basis() if basis is None else basis
        x0 = sphere_states(self.n, 64, 0.5) if starts is None else torch.as_tensor(
            starts, dtype=torch.float64)
        weights = torch.as_tensor(W, dtype=torch.float64)
        several = weights.ndim == 2
        weights = weights.reshape(-1 if several else 1, weights.shape[-1])
        k, S = len(weights), len(x0)
        x = x0.repeat(k, 1)
        W_of = weights.repeat_interleave(S, 0).unsqueeze(-1)  # (k S, l, 1): each start's policy
        Q, R = torch.tensor(self.Q), torch.tensor(self.R)
        half_RinvB0t = 0.5 * torch.tensor(np.linalg.solve(self.R, self.B0.T))
        f = self.dynamics()

        def policy(x):
            return -self._scale(x) * ((basis.jacobian(x).mT @ W_of)[..., 0] @ half_RinvB0t.T)

        def rate(x):
            u = policy(x)
            cost = (x @ Q * x).sum(-1) + (u @ R * u).sum(-1)
            return f(x, u), cost

        V0, J = self.value(x0).sum(), torch.zeros(len(x), dtype=torch.float64)
        with torch.no_grad():
            for _ in range(round(T / dt)):
                k1, c1 = rate(x)
                k2, c2 = rate(x + 0.5 * dt * k1)
                k3, c3 = rate(x + 0.5 * dt * k2)
                k4, c4 = rate(x + dt * k3)
                x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
                J = J + dt / 6 * (c1 + 2 * c2 + 2 * c3 + c4)
        totals = (J + self.value(x)).view(k, S).sum(-1)
        regrets = [float(total / V0 - 1) if torch.isfinite(total) else float("inf")
                   for total in totals]
        return regrets if several else regrets[0]


def sphere_states(n: int, count: int, radius: float, seed: int = 0) -> torch.Tensor:
    """``(count, n)`` seeded points on the sphere ``||x|| = radius`` (float64)."""
    x = torch.randn(count, n, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    return radius * x / x.norm(dim=1, keepdim=True)


def _whole(name, value, low, high=None):
    if isinstance(value, bool) or not isinstance(value, int) or value < low or (
            high is not None and value > high):
        bound = f">= {low}" if high is None else f"in [{low}, {high}]"
        raise ValueError(f"{name} must be an integer {bound}, got {value!r}")


def seeded(n: int, m: int | None = None, seed: int = 0, input_gain: str = "state",
           nonlinearity: float = 1.0, spread: float = 0.3) -> ConverseHJBPlant:
    """A random instance: ``P = I + spread M M^T / n``, ``Q = I``, ``R = I``, ``S``, ``B0`` seeded.

    ``B0 = I[:, :m] + 0.2 N[:, :m]`` (``m`` defaults to ``n``) and ``S`` (or
    ``S0``) the skew part of a normal matrix, scaled as the linear plants'
    (``sqrt(3/n)``). ``input_gain`` picks the family (:data:`INPUT_GAINS`);
    for ``'constant'`` each ``K_k`` is drawn as ``S0`` is, times
    ``nonlinearity``.
    """
    _whole("n", n, 2)
    m = n if m is None else m
    _whole("m", m, 1, n)
    if input_gain not in INPUT_GAINS:
        raise ValueError(f"input_gain must be one of {INPUT_GAINS}, got {input_gain!r}")
    for name, value in (("nonlinearity", nonlinearity), ("spread", spread)):
        if not np.isfinite(value) or value < 0:
            raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
    rng = np.random.default_rng(seed)
    M, N, K = (rng.standard_normal((n, n)) * np.sqrt(3.0 / n) for _ in range(3))
    P = np.eye(n) + spread * M @ M.T / n
    Q, R = np.eye(n), np.eye(m)
    S = 0.5 * (K - K.T)
    B0 = np.eye(n)[:, :m] + 0.2 * N[:, :m]
    A = np.linalg.solve(P, S - 0.5 * Q)
    half_BRB = 0.5 * B0 @ np.linalg.solve(R, B0.T)
    if input_gain == "state":
        return ConverseHJBPlant(A, B0, (half_BRB @ P).T, P, Q, R, "state")
    Ks = rng.standard_normal((n, n, n)) * np.sqrt(3.0 / n) * nonlinearity
    Ks = 0.5 * (Ks - Ks.transpose(0, 2, 1))
    # C^T[:, k n + j] = (P^-1 K_k)[:, j]: the unknown part sum_k sin(x_k) P^-1 K_k x
    Ct = np.concatenate([np.linalg.solve(P, Ks[k]) for k in range(n)], axis=1)
    return ConverseHJBPlant(A + half_BRB @ P, B0, Ct.T, P, Q, R, "constant")
