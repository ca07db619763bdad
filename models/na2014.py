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

That ``W*`` is not optimal for (42) (it is for the plant of ``models.vl2010``,
whose input gain is ``cos(2 x1) + 2``). The truth for the critic here is the
cost of its policy, :func:`policy_cost`, and the best weights in the basis,
``W_BEST``.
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
    """True plant (42): ``(B, 2), (B, 1) -> (B, 2)`` (or any leading dimensions for ``B``)."""
    x1, x2 = x.unbind(-1)
    c = torch.cos(2 * x1)
    s = c + 2
    # x2' = -0.5 x1 + 0.5 x2 ((cos 2x1 + 2)^2 - 1) + cos 2x1 + 2 u, in few tensor operations
    dx2 = torch.addcmul(c - 0.5 * x1 + 2 * u[..., 0], x2, s * s - 1, value=0.5)
    return torch.stack([x2 - x1, dx2], dim=-1)


def _f(x):
    c = torch.cos(2 * x[:, 0])
    return torch.stack([x[:, 1], x[:, 1] * (c + 2) ** 2, c], dim=-1)


def _f_jacobian(x):
    c, s = torch.cos(2 * x[:, 0]), torch.sin(2 * x[:, 0])
    zero, one = torch.zeros_like(c), torch.ones_like(c)
    return torch.stack([torch.stack([zero, one], -1),
                        torch.stack([-4 * x[:, 1] * (c + 2) * s, (c + 2) ** 2], -1),
                        torch.stack([-2 * s, zero], -1)], -2)


def regressor() -> Custom:
    """The identifier regressor ``f(x) = [x2, x2 (cos(2 x1) + 2)^2, cos(2 x1)]``.

    Its Jacobian written out: a compiled graph cannot hold ``torch.func``'s
    inside a loop (the policy improvement's rollouts, :mod:`torchadp.improvement.sensitivity`).
    """
    return Custom(_f, n_inputs=2, names=["x2", "x2 (cos(2 x1) + 2)^2", "cos(2 x1)"],
                  jacobian=_f_jacobian)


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


# -- the truth for the critic: the cost of the policy a weight vector gives ---------------------

#: the start set of :func:`policy_cost`: tracking errors at radii 0.1 and 0.5 in 8 directions,
#: at 4 phases of the reference (t0 = 0, pi/2, pi, 3 pi/2), each cost normalised by |e0|^2
START_RADII = (0.1, 0.5)
START_DIRECTIONS = 8
START_PHASES = 4
#: horizon and RK4 step of the cost integral (halving the step changes J by < 1e-9)
COST_HORIZON = 10.0
COST_DT = 0.01


def starts(dtype=torch.float64):
    """``(e0 (S, 2), t0 (S,))``: the 64 starting errors and start times of :func:`policy_cost`."""
    angles = torch.arange(START_DIRECTIONS, dtype=dtype) * (2 * torch.pi / START_DIRECTIONS)
    unit = torch.stack([torch.cos(angles), torch.sin(angles)], -1)
    e0 = torch.cat([r * unit for r in START_RADII])
    t0 = torch.arange(START_PHASES, dtype=dtype) * (2 * torch.pi / START_PHASES)
    return e0.repeat(START_PHASES, 1), t0.repeat_interleave(len(e0))


def policy_cost(W: torch.Tensor, horizon: float = COST_HORIZON, dt: float = COST_DT,
                basis=None):
    """``J(W)`` per weight vector, and whether each closed loop is admissible.

    ``W (K, 3)`` (or ``(3,)``) in :func:`critic_basis`; or ``W (K, l)`` in
    another critic ``basis`` (a :class:`~torchadp.bases.Basis` of the error,
    its gradient by its ``jacobian``). The true plant (42) with the exact steady-state
    control (18) (``C_hat = C``) and the feedback (28) of ``W``,
    ``ue = -1/2 R^-1 B^T grad Phi(e)^T W``, tracks the reference from each of
    the :func:`starts`; ``J`` is the mean over them of
    ``int_0^horizon (e^T Q e + ue^T R ue) dt / |e0|^2``, integrated with the
    state by RK4 (the control continuous, not sampled). Differentiable in
    ``W`` (autograd through the integration). Returns ``(J (K,), admissible
    (K,))``; admissible: every start's error at the horizon is below 1e-3 of
    where it began (the closed loop is stable from all of them), else ``J`` is
    inf. ``W1`` (the weight of ``e1^2``) does not act on the control, so ``J``
    does not depend on it.
    """
    W = torch.as_tensor(W, dtype=torch.float64)
    single = W.ndim == 1
    W = W.reshape(-1, 3 if basis is None else basis.n_features)
    e0, t0 = starts(W.dtype)
    S, K = len(t0), W.shape[0]
    # states (K, S, .): the starts' tables broadcast over the weight vectors (no copies)
    xd0, _ = reference(t0)
    x = (xd0 + e0).expand(K, S, 2)
    C = torch.tensor(C_TRUE, dtype=W.dtype)
    A_ = torch.tensor(A, dtype=W.dtype)
    w2, w3 = W[:, 1:2], 2 * W[:, 2:3]

    def feedback(e):  # ue = -1/2 R^-1 B^T dV/de = -dV/de2 (B = [0; 2], R = 1), (K, S)
        if basis is not None:
            grad = basis.jacobian(e.reshape(K * S, 2))[..., 1].reshape(K, S, -1)
            return torch.einsum("ksl,kl->ks", grad, W).neg()
        return torch.addcmul(w2 * e[..., 0], w3, e[..., 1]).neg()  # dV/de2 = W2 e1 + 2 W3 e2

    # the reference and the steady-state control depend on time only: at every stage time
    # of every step, for the S starts, in one call each (the loop's cost is per operation)
    steps = round(horizon / dt)
    ti = t0 + (torch.arange(steps, dtype=W.dtype) * dt)[:, None]       # (steps, S)
    stages = torch.stack([ti, ti + dt / 2, ti + dt])                   # (3, steps, S)
    xd, xd_dot = reference(stages.reshape(-1))
    us = (xd_dot - xd @ A_.T - _f(xd) @ C)[:, 1] / 2  # B^+ = [0, 1/2]
    xd, us = xd.reshape(3, steps, S, 2), us.reshape(3, steps, S)

    ones = torch.ones(2, 1, dtype=W.dtype)

    def f(stage, i, z):
        x = z[..., :2]
        e = x - xd[stage, i]
        ue = feedback(e)[..., None]
        # |e|^2 as a product: a sum over a last dimension of 2 costs 5 times as much
        return torch.cat([dynamics(x, us[stage, i, :, None] + ue),
                          torch.addcmul((e * e) @ ones, ue, ue)], -1)

    z = torch.cat([x, x.new_zeros(K, S, 1)], -1)
    for i in range(steps):
        k1 = f(0, i, z)
        k2 = f(1, i, z + dt / 2 * k1)
        k3 = f(1, i, z + dt / 2 * k2)
        k4 = f(2, i, z + dt * k3)
        z = z + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    e_end = z[..., :2] - reference(t0 + horizon)[0]
    norm0 = (e0 * e0).sum(-1)
    cost = (z[..., 2] / norm0).mean(-1)
    admissible = ((e_end * e_end).sum(-1) < 1e-6 * norm0).all(-1)
    cost = torch.where(admissible, cost, torch.full_like(cost, float("inf")))
    return (cost[0], admissible[0]) if single else (cost, admissible)


#: ``W_best = argmin J(W)`` (``W1`` free; the paper's 0.5), from
#: ``python -m experiments.na2014_best`` (L-BFGS on the autograd gradient, |dJ/dW| = 2e-8 there)
W_BEST = [0.5, 0.071742248, 1.556009165]
#: ``J`` of ``W_BEST``, of ``W_hat(0) = [1, 1, 1]`` and of the paper's ``W*``, same command
J_BEST, J_W0, J_PAPER = 1.8943504, 2.3391633, 2.0932520
