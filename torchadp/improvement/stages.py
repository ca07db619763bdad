"""The rollouts' pieces: the identified model, the closed loop's rate, an RK4 step of the state and its cost.

:func:`~torchadp.improvement.rollout.closed_loop_cost` is built of them, and so
are the packaged step and its adjoint (:mod:`.adjoint`).
"""

from __future__ import annotations

import torch

from ..compile import small


def rollout_rate(controller, dynamics, grad_value, learnt):
    """``rate(x, xd, us) -> (x', running cost)`` of the rollouts under the critic's policy.

    ``grad_value``: ``e -> W^T grad Phi(e)`` (:func:`value_gradient`);
    ``learnt``: each rollout's learnt input matrix, or None
    (:func:`rollout_input_matrix`).
    """
    ident, critic = controller.identifier, controller.critic

    def rate(x, xd, us):
        e = x - xd
        g = ident.input_matrix(x) if learnt is None else learnt
        dV = grad_value(e)                                      # (B S, n): dV/de
        ue = -small.linear(dV if g is None else (dV.unsqueeze(1) @ g).squeeze(1),
                           critic.feedback_gain(g))
        running = (small.linear(e, critic.Q) * e).sum(-1) + (small.linear(ue, critic.R)
                                                            * ue).sum(-1)
        return dynamics(x, us + ue), running

    return rate


def rollout_step(rate, x, cost, dt: float, xd, us):
    """One RK4 step of the state ``x`` and the cost ``cost``; ``xd``, ``us``: ``(3, B S, .)``,
    the reference and the steady-state control at the step's start, middle and end."""
    k1, c1 = rate(x, xd[0], us[0])
    k2, c2 = rate(x + (0.5 * dt) * k1, xd[1], us[1])
    k3, c3 = rate(x + (0.5 * dt) * k2, xd[1], us[1])
    k4, c4 = rate(x + dt * k3, xd[2], us[2])
    return (x + (dt / 6) * (k1 + 2 * (k2 + k3) + k4),
            cost + (dt / 6) * (c1 + 2 * (c2 + c3) + c4))


def rollout_figures(x, cost, e0, xd_end, Bn: int, decay: float):
    """``(J, stable, finite)``, each ``(B,)``, of the rollouts' final states and costs
    (:func:`closed_loop_cost`; ``J`` finite-valued where a run is not finite)."""
    S = e0.shape[0] // Bn
    norm0 = (e0 * e0).sum(-1)
    e_end = x - xd_end
    finite = (torch.isfinite(x).all(-1) & torch.isfinite(cost)).reshape(Bn, S).all(-1)
    stable = ((e_end * e_end).sum(-1) <= decay ** 2 * norm0).reshape(Bn, S).all(-1) & finite
    return (cost / norm0).reshape(Bn, S).mean(-1), stable, finite


def identified_model(ident, C_hat, S: int, learnt=None):
    """``(x (R S, n), u) -> A x + C_hat^T f(x) + B u`` of each run's ``C_hat (R, p, n)``, for
    its ``S`` rollouts (``learnt``: their input matrices, :func:`rollout_input_matrix`).

    A regressor ``f = inner M`` (:meth:`~torchadp.bases.Basis.linear_map`, a
    whitening) is evaluated as ``(M C_hat)^T inner(x)`` (:func:`inner_weights`):
    the map goes into the weights once, not into each rollout's every stage.
    """
    return inner_model(ident, *inner_weights(ident, C_hat), S, learnt)


def inner_weights(ident, C_hat):
    """``(inner, M C_hat)``: the regressor's inner features and their weights (``linear_map``)."""
    inner, M = ident.regressor.linear_map()
    return inner, C_hat if M is None else M.to(C_hat) @ C_hat


def inner_model(ident, inner, C_inner, S: int, learnt=None):
    """:func:`identified_model` of the weights ``C_inner = M C_hat`` of ``inner``'s features."""
    R, n = C_inner.shape[0], ident.n

    def model(x, u):  # the product with the weights batched per run
        unknown = torch.bmm(inner(x).view(R, S, -1), C_inner).view(R * S, n)
        return (small.linear(x, ident.A) + unknown
                + ident.input_effect(u, ident.input_matrix(x) if learnt is None else learnt))

    return model


def rollout_input_matrix(ident, C_hat, S: int):
    """A learnt ``B_hat`` of each run's ``C_hat`` for each of its ``S`` rollouts, ``(B S, n, m)``;
    None where the input matrix is known (constant, or ``g(x)`` of the state)."""
    if not ident.learns_input:
        return None
    return ident.input_matrix(None, C_hat).repeat_interleave(S, 0)


def value_gradient(basis, W, S):
    """``e -> W^T grad Phi(e)``, ``(B S, n) -> (B S, n)``, for the weights ``W (B, l)`` of each run.

    A quadratic basis gives it as one product per run (``e (M + M^T)``,
    batched over the run's ``S`` starts: a batch of tiny matrices is slow).
    """
    T = basis.quadratic_form()
    if T is None:
        W_rep = W.repeat_interleave(S, 0)
        return lambda e: (W_rep.unsqueeze(-1) * basis.jacobian(e)).sum(1)
    M = torch.einsum("bf,fij->bij", W, T.to(W))
    M = M + M.mT  # symmetric: e M = (M e)^T
    Bn, n = M.shape[0], M.shape[1]
    return lambda e: torch.bmm(e.view(Bn, S, n), M).view(Bn * S, n)
