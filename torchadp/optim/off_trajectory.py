"""HJB samples (33) off the trajectory, for the critic law: excitation that needs no probing."""

from __future__ import annotations

import functools
import math

import torch

from ..compile import small
from ..utils import validation as check


@functools.lru_cache(maxsize=None)
def _r_sequence_steps(n: int) -> tuple[float, ...]:
    """``frac(g^-(i+1))``, ``i < n``, with ``g > 1`` the root of ``g^(n + 1) = g + 1``.

    The steps of Roberts' R_n low-discrepancy sequence (once per ``n``: the
    loop asks at every sample).
    """
    g = 2.0
    for _ in range(60):
        g = (1 + g) ** (1 / (n + 1))
    return tuple(math.fmod(g ** -(i + 1), 1.0) for i in range(n))


class OffTrajectorySamples:
    r"""``count`` HJB samples a step at errors off the trajectory, through the identified model.

    Along the trajectory the HJB relation (33) is sampled where the error is:
    once it is small the critic law's ``P2`` loses excitation (Lemma 3). The
    relation holds at any error, though, so at each sample the loop also
    evaluates it at the points ``e_j`` of :meth:`points`, at the current
    reference, with the identified model and the current weights:

    .. math::
        \xi_j = \nabla\Phi(e_j) \left[A e_j + \hat C^T (f(x_d + e_j) - f(x_d))
                + B u_e(e_j)\right], \qquad
        \Theta_j = e_j^T Q e_j + u_e(e_j)^T R u_e(e_j),

    and the critic law (:class:`~torchadp.optim.ParameterEstimationError`
    with ``off_trajectory=``) adds their mean, each sample
    ``[xi_j; -Theta_j]`` divided by ``|xi_j|``, held over the interval, to its
    filtered ``P2``, ``Q2`` (34):
    ``P2' = -ell P2 + xi xi^T + mean_j xi_j xi_j^T / |xi_j|^2``. Each
    normalised sample adds exactly 1 to ``trace(P2)`` (a point with
    ``xi_j = 0`` adds nothing), and a sample's scaling leaves its relation
    (33) as it is, so ``P2``'s scale does not depend on where the points are
    (``1 / ell`` at most for ``trace(P2)``: a critic gain means the same for
    any spread). Where the basis holds ``V*`` (a linear plant's
    quadratic, Vamvoudakis-Lewis) the law then converges without probing.

    The default points are Gaussian with standard deviation
    ``spread max(scale, floor) / sqrt(n)`` per entry (so ``E|e_j|^2`` is
    ``(spread max(scale, floor))^2``), ``scale`` the largest tracking error
    the run has seen; they are quasi-random (Roberts' R_n sequence through the
    normal quantile, point ``k count + j`` at the ``k``-th sample), so a run
    is reproducible and resumes exactly without random state. Subclass and
    override :meth:`points` for another distribution.

    Parameters
    ----------
    count : int, default 32
        Points a sample.
    spread : float, default 1.0
        Their size relative to the error scale.
    floor : float, default 1.0
        The smallest error scale (a regulator from ``x(0) = 0`` has seen no error).
    """

    def __init__(self, count: int = 32, spread: float = 1.0, floor: float = 1.0):
        self.count = check.positive_int("count", count)
        self.spread = check.positive_float("spread", spread)
        self.floor = check.positive_float("floor", floor)

    def points(self, index: torch.Tensor, scale: torch.Tensor, n: int) -> torch.Tensor:
        """Errors ``(B, count, n)`` for the ``index``-th sample ``(B,)`` of runs of error ``scale (B,)``."""
        alpha = torch.tensor(_r_sequence_steps(n), dtype=scale.dtype, device=scale.device)
        k = index[:, None] * self.count + torch.arange(self.count, dtype=scale.dtype,
                                                       device=scale.device)   # (B, count)
        u = torch.frac(0.5 + k[..., None] * alpha)                            # (B, count, n)
        z = math.sqrt(2) * torch.erfinv((2 * u - 1).clamp(-1 + 1e-12, 1 - 1e-12))
        size = self.spread * scale.clamp(min=self.floor) / math.sqrt(n)
        return size[:, None, None] * z

    def samples(self, controller, e, xd, f_xd, C_hat, W_hat) -> torch.Tensor:
        """The normalised samples ``[xi_j; -Theta_j] / |xi_j|``, ``(B, count, l + 1)`` (0 where ``xi_j = 0``).

        ``e (B, N, n)`` the points; ``xd (B, n)``, ``f_xd (B, p)`` the reference
        and its regressor at the sample; ``C_hat (B, p, n)``, ``W_hat (B, l)``
        the current estimates.
        """
        ident, critic = controller.identifier, controller.critic
        Bn, N, n = e.shape
        x = (xd[:, None] + e).reshape(Bn * N, n)
        flat = e.reshape(Bn * N, n)
        unknown = torch.bmm((ident.regressor(x).view(Bn, N, -1) - f_xd[:, None]), C_hat)
        g = (ident.input_matrix(x) if not ident.learns_input  # (a learnt B_hat: each run's own)
             else ident.input_matrix(None, C_hat).repeat_interleave(N, 0))
        grad_phi = critic.basis.jacobian(flat)
        ue = critic.control(flat, grad_phi, W_hat.repeat_interleave(N, 0), g)
        e_dot = (small.linear(flat, ident.A) + unknown.reshape(Bn * N, n)
                 + ident.input_effect(ue, g))
        xi, target = critic.hjb_regression(flat, e_dot, ue, grad_phi)
        sample = torch.cat([xi, target[:, None]], -1)
        size = xi.norm(dim=-1, keepdim=True)
        return torch.where(size > 0, sample / size.clamp(min=torch.finfo(size.dtype).tiny),
                           torch.zeros_like(sample)).view(Bn, N, -1)
