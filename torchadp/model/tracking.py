"""The tracking controller of Section IV: ``u = us + ue`` (eqs. (18), (28), (29))."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from ..compile import small
from .critic import Critic
from .identifier import Identifier


@dataclass
class ControlSample:
    """Everything the controller computes at one sample (all batch-first)."""

    u: torch.Tensor         # (B, m) applied control, eq. (29)
    us: torch.Tensor        # (B, m) steady-state control, eq. (18)
    ue: torch.Tensor        # (B, m) optimal feedback at the sample, eq. (28)
    e: torch.Tensor         # (B, n) tracking error x - xd
    xi: torch.Tensor | None      # (B, l) HJB regressor, eq. (33) (None: not asked for)
    target: torch.Tensor | None  # (B,) -Theta, eq. (33)
    grad_phi: torch.Tensor  # (B, l, n) critic basis Jacobian at e
    drift: torch.Tensor     # (B, n) identified error dynamics (19) without the feedback
    x: torch.Tensor         # (B, n) measured state
    xd_dot: torch.Tensor    # (B, n) reference derivative
    input_matrix: torch.Tensor | None = None  # (B, n, m) g(x), for a state-dependent gain


class TrackingController(nn.Module):
    """Adaptive optimal tracking control from an identifier and a critic.

    * steady-state control (18): ``us = B^+ (xd' - A xd - C_hat^T f(xd))``,
      ``B^+`` the Moore-Penrose inverse (``g(xd)^+`` for a state-dependent
      input gain ``g``);
    * feedback (28): ``ue = -1/2 R^-1 B^T grad Phi(e)^T W_hat``;
    * control (29): ``u = us + ue``.

    Parameters
    ----------
    identifier : Identifier
    critic : Critic
        Must share ``B``, the state size and the batch size with ``identifier``.
    """

    def __init__(self, identifier: Identifier, critic: Critic):
        super().__init__()
        if not isinstance(identifier, Identifier):
            raise ValueError(f"identifier must be an Identifier, got {type(identifier).__name__}")
        if not isinstance(critic, Critic):
            raise ValueError(f"critic must be a Critic, got {type(critic).__name__}")
        if (critic.Q.dtype, critic.Q.device) != (identifier.A.dtype, identifier.A.device):
            raise ValueError(
                f"critic and identifier must share dtype and device, got "
                f"{critic.Q.dtype}/{critic.Q.device} and "
                f"{identifier.A.dtype}/{identifier.A.device}")
        if (critic.input_gain is None) != (identifier.input_gain is None) or (
                critic.input_gain is not None and critic.input_gain is not identifier.input_gain):
            raise ValueError("critic and identifier must have the same input gain: the same "
                             "constant matrix B, or the same callable g(x)")
        if critic.B is not None and (critic.B.shape != identifier.B.shape
                                     or not torch.allclose(critic.B, identifier.B)):
            raise ValueError("critic.B must equal identifier.B (the same known input matrix), got "
                             f"{critic.B.tolist()} and {identifier.B.tolist()}")
        if critic.batch_size != identifier.batch_size:
            raise ValueError(f"critic and identifier must have the same batch_size, got "
                             f"{critic.batch_size} and {identifier.batch_size}")
        self.identifier, self.critic = identifier, critic
        # (a learnt input matrix moves: solved for at each use)
        self.register_buffer("B_pinv", None if identifier.B is None or identifier.learns_input
                             else torch.linalg.pinv(identifier.B))

    def reset(self) -> None:
        """Reset the identifier and the critic (``C_hat = C0``, ``W_hat = W0``, filters zero)."""
        self.identifier.reset()
        self.critic.reset()

    def steady_state(self, xd: torch.Tensor, xd_dot: torch.Tensor,
                     f_xd: torch.Tensor | None = None,
                     C_hat: torch.Tensor | None = None) -> torch.Tensor:
        """``us = B^+ (xd' - A xd - C_hat^T f(xd))``, shape ``(B, m)`` (eq. (18)).

        With a state-dependent input gain, ``g(xd)^+ = (g^T g)^-1 g^T`` in place
        of ``B^+`` (``g(xd)`` of full column rank ``m``, as an input gain is).
        """
        return self.input_inverse(xd_dot - self.identifier.drift(xd, f_xd, C_hat), xd, C_hat)

    def input_inverse(self, v: torch.Tensor, x: torch.Tensor,
                      C_hat: torch.Tensor | None = None) -> torch.Tensor:
        """``B^+ v``, or ``g(x)^+ v`` for a state-dependent input gain, shape ``(B, m)``.

        A learnt input matrix ``B_hat`` (of ``C_hat``, default the identifier's) takes ``B``'s place.
        """
        if self.B_pinv is not None:
            return small.linear(v, self.B_pinv)
        return small.solve_normal(self.identifier.input_matrix(x, C_hat), v)

    def forward(self, x, xd, xd_dot, f_x=None, f_xd=None, feedforward=None, C_hat=None,
                W_hat=None, hold: float | None = None, hjb: bool = True) -> ControlSample:
        """Control and HJB sample at measured state ``x`` and reference ``xd``, ``xd'``.

        ``f_x``, ``f_xd`` are ``f(x)``, ``f(xd)`` if already computed.
        ``feedforward = (xd, xd', f(xd))`` at another time (the middle of the
        coming hold interval, in :func:`~torchadp.simulate`) is used for ``us``
        instead of the sample's. ``C_hat``, ``W_hat`` default to the modules'
        own estimates (the online loop passes its current ones). ``hold``: see
        :meth:`with_weights`. ``hjb=False`` leaves the HJB sample out (``xi``,
        ``target`` None), for a loop with no critic law.
        """
        ident = self.identifier
        f_x = ident.regressor(x) if f_x is None else f_x
        f_xd = ident.regressor(xd) if f_xd is None else f_xd
        e = x - xd
        us = (self.steady_state(xd, xd_dot, f_xd, C_hat) if feedforward is None
              else self.steady_state(*feedforward, C_hat))
        # identified error dynamics (19) before the feedback (eps terms unknown, left out)
        drift = ident.drift(e, f_x - f_xd, C_hat)
        learnt = ident.input_matrix(x, C_hat) if ident.learns_input else None
        return self._feedback(e, us, self.critic.basis.jacobian(e), drift, W_hat, hold, x, xd_dot,
                              learnt, hjb=hjb)

    def with_weights(self, sample: ControlSample, W_hat=None,
                     hold: float | None = None) -> ControlSample:
        """``sample`` with its feedback, HJB sample and control recomputed for ``W_hat``.

        Reuses the sample's error, steady-state control and basis Jacobian.
        With ``hold`` (the length of the hold interval that follows), the
        applied feedback is ``ue`` at the middle of the interval, at the error
        the identified dynamics predict there (``e + hold/2 e_dot``): the held
        control then matches the continuous control (29) to ``O(hold^2)``, as
        the mid-interval feed-forward does; without, ``ue`` at the sample.
        """
        return self._feedback(sample.e, sample.us, sample.grad_phi, sample.drift, W_hat, hold,
                              sample.x, sample.xd_dot, sample.input_matrix)

    def _feedback(self, e, us, grad_phi, drift, W_hat, hold, x, xd_dot, input_matrix=None,
                  hjb=True) -> ControlSample:
        critic, ident = self.critic, self.identifier
        if input_matrix is None:
            input_matrix = ident.input_matrix(x)
        ue = critic.control(e, grad_phi, W_hat, input_matrix)
        e_dot = drift + ident.input_effect(ue, input_matrix)
        xi, target = critic.hjb_regression(e, e_dot, ue, grad_phi) if hjb else (None, None)
        held = ue
        if hold is not None:
            half = 0.5 * hold
            g_mid = (input_matrix if input_matrix is None or ident.learns_input  # (constant)
                     else ident.input_matrix(x + half * (e_dot + xd_dot)))
            held = critic.control(e + half * e_dot, W_hat=W_hat, input_matrix=g_mid)
        return ControlSample(u=us + held, us=us, ue=ue, e=e, xi=xi, target=target,
                             grad_phi=grad_phi, drift=drift, x=x, xd_dot=xd_dot,
                             input_matrix=input_matrix)
