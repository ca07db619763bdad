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
    return torch.stack(_rates(x1, x2, u[..., 0]), dim=-1)


def _rates(x1, x2, u):
    """``(x1', x2')`` of plant (42), each the shape of ``x1``, ``x2`` and ``u``."""
    c = torch.cos(2 * x1)
    s = c + 2
    # x2' = -0.5 x1 + 0.5 x2 ((cos 2x1 + 2)^2 - 1) + cos 2x1 + 2 u, in few tensor operations
    return x2 - x1, torch.addcmul(torch.add(c, x1, alpha=-0.5).add_(u, alpha=2), x2, s * s - 1,
                                  value=0.5)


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
    C = torch.tensor(C_TRUE, dtype=W.dtype)
    A_ = torch.tensor(A, dtype=W.dtype)
    w2, w3 = -W[:, 1:2], -2 * W[:, 2:3]

    def feedback(e1, e2):  # ue = -1/2 R^-1 B^T dV/de = -dV/de2 (B = [0; 2], R = 1), (K, S)
        if basis is not None:
            grad = basis.jacobian(torch.stack([e1, e2], -1).reshape(K * S, 2))[..., 1]
            return torch.einsum("ksl,kl->ks", grad.reshape(K, S, -1), W).neg()
        return torch.addcmul(w2 * e1, w3, e2)  # -dV/de2 = -(W2 e1 + 2 W3 e2)

    # the reference and the steady-state control depend on time only: at every stage time
    # of every step, for the S starts, in one call each; then one (S,) row per stage and step
    # (the loop's cost is per tensor operation: the states are (K, S) tensors of their own,
    # the starts' rows broadcast over the K weight vectors)
    steps = round(horizon / dt)
    ti = t0 + (torch.arange(steps, dtype=W.dtype) * dt)[:, None]       # (steps, S)
    stages = torch.stack([ti, ti + dt / 2, ti + dt])                   # (3, steps, S)
    xd, xd_dot = reference(stages.reshape(-1))
    us = (xd_dot - xd @ A_.T - _f(xd) @ C)[:, 1] / 2  # B^+ = [0, 1/2]
    xd = xd.reshape(3, steps, S, 2)
    rows = [(xd[k, ..., 0].unbind(0), xd[k, ..., 1].unbind(0), us.reshape(3, steps, S)[k]
             .unbind(0)) for k in range(3)]

    def f(stage, i, x1, x2):
        xd1, xd2, us_ = (row[i] for row in rows[stage])
        e1, e2 = x1 - xd1, x2 - xd2
        ue = feedback(e1, e2)
        # e^T Q e + ue^T R ue with Q = I, R = 1
        return (*_rates(x1, x2, us_ + ue), torch.addcmul(torch.addcmul(e1 * e1, e2, e2), ue, ue))

    x1, x2 = (reference(t0)[0] + e0).expand(K, S, 2).unbind(-1)
    cost = x1.new_zeros(K, S)
    for i in range(steps):
        k1 = f(0, i, x1, x2)
        k2 = f(1, i, torch.add(x1, k1[0], alpha=dt / 2), torch.add(x2, k1[1], alpha=dt / 2))
        k3 = f(1, i, torch.add(x1, k2[0], alpha=dt / 2), torch.add(x2, k2[1], alpha=dt / 2))
        k4 = f(2, i, torch.add(x1, k3[0], alpha=dt), torch.add(x2, k3[1], alpha=dt))
        x1, x2, cost = (torch.add(z, a, alpha=dt / 6).add_(b, alpha=dt / 3)
                        .add_(c, alpha=dt / 3).add_(d, alpha=dt / 6)
                        for z, a, b, c, d in zip((x1, x2, cost), k1, k2, k3, k4))
    xd_end = reference(t0 + horizon)[0]
    e1, e2 = x1 - xd_end[:, 0], x2 - xd_end[:, 1]
    norm0 = (e0 * e0).sum(-1)
    admissible = (torch.addcmul(e1 * e1, e2, e2) < 1e-6 * norm0).all(-1)
    cost = (cost / norm0).mean(-1)
    cost = torch.where(admissible, cost, torch.full_like(cost, float("inf")))
    return (cost[0], admissible[0]) if single else (cost, admissible)


#: ``W_best = argmin J(W)`` (``W1`` free; the paper's 0.5), from
#: ``python -m experiments.na2014_best`` (L-BFGS on the autograd gradient, |dJ/dW| = 2e-8 there)
W_BEST = [0.5, 0.071742248, 1.556009165]
#: ``J`` of ``W_BEST``, of ``W_hat(0) = [1, 1, 1]`` and of the paper's ``W*``, same command
J_BEST, J_W0, J_PAPER = 1.8943504, 2.3391633, 2.0932520
