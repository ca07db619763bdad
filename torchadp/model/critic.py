"""The critic of Section IV: ``V(e) ~ W^T Phi(e)`` and the control it gives, (27)-(28), (33)."""

from __future__ import annotations

import torch
from torch import nn

from ..bases import Basis
from ..compile import small
from ..utils import validation as check


class Critic(nn.Module):
    """Critic ``V_hat(e) = W_hat^T Phi(e)`` (eq. (27)) for the cost (2).

    There is no actor: the critic's weights give the control directly,
    ``ue = -1/2 R^-1 B^T grad Phi(e)^T W_hat`` (eq. (28), Remark 5). The HJB
    equation (32) is linear in the ideal weights, ``Theta = -W*^T Xi - eps_HJB``
    (eq. (33)), with

    ``Xi = grad Phi(e) e_dot``,  ``Theta = e^T Q e + ue^T R ue``,

    where ``e_dot = A e + C_hat^T (f(x) - f(xd)) + B ue`` is the identified
    error dynamics (19). :meth:`hjb_regression` returns that sample
    ``(Xi, -Theta)`` for a :class:`~torchadp.optim.ParameterEstimationError`
    law (eq. (38)).

    Parameters
    ----------
    basis : Basis
        ``Phi: R^n -> R^l``.
    B : array-like (n, m), or callable
        Known input matrix; or a known state-dependent input gain
        ``g: (B, n) -> (B, n, m)`` (the same callable as the identifier's), so
        ``ue = -1/2 R^-1 g(x)^T grad Phi(e)^T W_hat``; :meth:`control` then
        takes ``input_matrix = g(x)``. Dtype and device follow ``Q`` then.
    Q : array-like (n, n)
        State weight, symmetric positive definite.
    R : array-like (m, m)
        Control weight, symmetric positive definite.
    W0 : array-like (l,) or (B, l), optional
        Initial weights; zero by default. Choose weights whose control is
        admissible (stabilising): a zero critic gives no feedback at all.
    batch_size : int, default 1
    """

    def __init__(self, basis: Basis, B, Q, R, W0=None, batch_size: int = 1):
        super().__init__()
        if not isinstance(basis, Basis):
            raise ValueError(f"basis must be a Basis, got {type(basis).__name__}")
        if callable(B):
            n = basis.n_inputs
            like = check.matrix("Q", Q, (n, n))
            B, self.input_gain, m = check.input_gain("B", B, n, like)
        else:
            B, self.input_gain = check.matrix("B", B, (None, None)), None
            like = B
            n, m = B.shape
            if basis.n_inputs != n:
                raise ValueError(f"basis takes {basis.n_inputs} inputs but the plant has "
                                 f"n = {n} states (from B)")
        check.basis_follows("basis", basis, like)
        Q = check.spd("Q", Q, n, dtype=like.dtype, device=like.device)
        R = check.spd("R", R, m, dtype=like.dtype, device=like.device)
        bs = check.batch_size(batch_size)
        l = basis.n_features
        self.basis, self.n, self.m, self.l = basis, n, m, l
        self.register_buffer("B", B)  # None with a state-dependent input gain
        self.register_buffer("Q", Q)
        self.register_buffer("R", R)
        # ue = -grad Phi^T W @ G^T with G = 1/2 R^-1 B^T, precomputed once (1/2 R^-1 with g(x))
        self.register_buffer("G", 0.5 * torch.linalg.solve(R, B.mT if B is not None else
                                                           torch.eye(m, dtype=R.dtype,
                                                                     device=R.device)))
        # 1/2 R^-1 alone: for an input matrix given at each call (learnt), not kept in checkpoints
        self.register_buffer("G_input", 0.5 * torch.linalg.inv(R), persistent=False)
        W0 = torch.zeros(l) if W0 is None else W0
        self.register_buffer("W0", check.batched("W0", W0, bs, (l,), dtype=like.dtype,
                                                 device=like.device))
        self.W_hat = nn.Parameter(self.W0.clone(), requires_grad=False)

    @property
    def batch_size(self) -> int:
        return self.W_hat.shape[0]

    @torch.no_grad()
    def reset(self) -> None:
        """Put ``W_hat`` back to ``W0``, for a fresh run."""
        self.W_hat.copy_(self.W0)

    def value(self, e: torch.Tensor) -> torch.Tensor:
        """``V_hat(e) = W_hat^T Phi(e)``, shape ``(B,)`` (eq. (27))."""
        return (self.basis(e) * self.W_hat).sum(-1)

    def control(self, e: torch.Tensor, grad_phi: torch.Tensor | None = None,
                W_hat: torch.Tensor | None = None,
                input_matrix: torch.Tensor | None = None) -> torch.Tensor:
        """``ue = -1/2 R^-1 B^T grad Phi(e)^T W_hat``, shape ``(B, m)`` (eq. (28)).

        ``W_hat`` defaults to the module's own weights. With a state-dependent
        input gain, ``input_matrix = g(x)`` ``(B, n, m)`` at the measured state
        takes the place of ``B``; so does a learnt ``B_hat`` (an identifier's
        ``input_set``) for a critic of a constant ``B``.
        """
        grad_phi = self.basis.jacobian(e) if grad_phi is None else grad_phi
        W_hat = self.W_hat if W_hat is None else W_hat
        dV = small.matmul(W_hat.unsqueeze(1), grad_phi).squeeze(1)  # (B, n): dV/de
        if input_matrix is None:
            if self.input_gain is not None:
                raise ValueError("this critic has a state-dependent input gain: pass "
                                 "input_matrix = g(x) at the measured state")
            return -small.linear(dV, self.G)
        return -small.linear(small.matmul(dV.unsqueeze(1), input_matrix).squeeze(1),
                             self.feedback_gain(input_matrix))

    def feedback_gain(self, input_matrix) -> torch.Tensor:
        """``G`` of ``ue = -dV G^T``: ``1/2 R^-1 B^T`` for ``B``, ``1/2 R^-1`` for ``dV`` times an ``input_matrix``."""
        if input_matrix is None:
            return self.G
        return self.G if self.input_gain is not None else self.G_input

    def hjb_regression(self, e, e_dot, ue, grad_phi=None):
        """Sample ``(Xi, -Theta)`` of the HJB relation (33), shapes ``(B, l)`` and ``(B,)``."""
        grad_phi = self.basis.jacobian(e) if grad_phi is None else grad_phi
        xi = small.matmul(grad_phi, e_dot.unsqueeze(-1)).squeeze(-1)
        theta = (small.linear(e, self.Q) * e).sum(-1) + (small.linear(ue, self.R) * ue).sum(-1)
        return xi, -theta
