"""The adaptive identifier of Section III: filters (4) and the regression (11)."""

from __future__ import annotations

import torch
from torch import nn

from . import _validation as check
from .bases import Basis
from .discretize import foh_coefficients


class Identifier(nn.Module):
    """Identifier model ``x' = A x + B u + C^T f(x) + eps`` (eq. (3)) with filters (4).

    Holds the estimate ``C_hat`` (a parameter of shape ``(B, p, n)``, updated by
    a :class:`~torchadp.optim.ParameterEstimationError` law, eq. (7)) and the
    filter states ``x_f``, ``u_f``, ``f_f`` of ``k z' + z = input``. It
    produces the sample of the linear regression (11),

    ``phi = f_f``,  ``y = (x - x_f)/k - A x_f - B u_f = C^T f_f + eps_f``,

    that the law consumes.

    The filters are integrated exactly between samples with ``x`` and ``f(x)``
    linear (first-order hold) and ``u`` held (the controller is sampled), see
    :mod:`torchadp.discretize`; the step may equal ``k`` (the paper's
    ``k = dt = 1e-3``) or exceed it.

    Parameters
    ----------
    A : array-like (n, n)
        Known linear part.
    B : array-like (n, m)
        Known input matrix.
    regressor : Basis
        The regressor ``f: R^n -> R^p``.
    k : float
        Filter constant ``k > 0``.
    C0 : array-like (p, n) or (B, p, n), optional
        Initial estimate; zero by default (the paper's ``C_hat(0) = 0``).
    batch_size : int, default 1
        Number of independent runs ``B``.
    filter_init : {'measurement', 'zero'}
        ``'measurement'`` starts ``x_f, u_f, f_f`` at the first sample, which
        avoids the spurious ``x(0)/k`` term that zero filters put into ``Q1``
        when ``x(0) != 0``; ``'zero'`` is the paper's ``x_f(0) = 0``.
    """

    def __init__(self, A, B, regressor: Basis, k: float, C0=None, batch_size: int = 1,
                 filter_init: str = "measurement"):
        super().__init__()
        if not isinstance(regressor, Basis):
            raise ValueError(f"regressor must be a Basis, got {type(regressor).__name__}")
        A = check.matrix("A", A, (None, None))
        n = A.shape[0]
        if A.shape != (n, n):
            raise ValueError(f"A must be square (n, n), got {tuple(A.shape)}")
        B = check.matrix("B", B, (n, None), dtype=A.dtype)
        if regressor.n_inputs != n:
            raise ValueError(f"regressor takes {regressor.n_inputs} inputs but the plant has "
                             f"n = {n} states (from A)")
        if filter_init not in ("measurement", "zero"):
            raise ValueError(f"filter_init must be 'measurement' or 'zero', got {filter_init!r}")
        self.k = check.positive_float("k", k)
        bs = check.batch_size(batch_size)
        p, m = regressor.n_features, B.shape[1]
        self.n, self.m, self.p, self.filter_init = n, m, p, filter_init
        self.regressor = regressor
        self.register_buffer("A", A)
        self.register_buffer("B", B)
        C0 = torch.zeros(p, n, dtype=A.dtype) if C0 is None else C0
        self.C_hat = nn.Parameter(check.batched("C0", C0, bs, (p, n), dtype=A.dtype),
                                  requires_grad=False)
        for name, size in (("x", n), ("x_f", n), ("u_f", m), ("f_x", p), ("f_f", p)):
            self.register_buffer(name, torch.zeros(bs, size, dtype=A.dtype))

    @property
    def batch_size(self) -> int:
        return self.C_hat.shape[0]

    @torch.no_grad()
    def start(self, x: torch.Tensor, u: torch.Tensor) -> None:
        """Take the first sample ``x`` ``(B, n)`` and the first control ``u`` ``(B, m)``."""
        self.x.copy_(x)
        self.f_x.copy_(self.regressor(x))
        if self.filter_init == "measurement":
            self.x_f.copy_(x)
            self.u_f.copy_(u)
            self.f_f.copy_(self.f_x)
        else:
            for buf in (self.x_f, self.u_f, self.f_f):
                buf.zero_()

    @torch.no_grad()
    def update(self, x: torch.Tensor, u_held: torch.Tensor, dt: float) -> None:
        """Advance the filters (4) to the new sample ``x``; ``u_held`` was applied since the last."""
        decay, c0, c1 = foh_coefficients(1.0 / self.k, dt)
        c0, c1 = c0 / self.k, c1 / self.k  # the input of k z' + z = v is v / k
        f_x = self.regressor(x)
        self.x_f.mul_(decay).add_(c0 * self.x + c1 * x)
        self.f_f.mul_(decay).add_(c0 * self.f_x + c1 * f_x)
        self.u_f.mul_(decay).add_((c0 + c1) * u_held)
        self.x.copy_(x)
        self.f_x.copy_(f_x)

    def regression(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The current sample ``(phi, y) = (f_f, (x - x_f)/k - A x_f - B u_f)`` of eq. (11)."""
        y = (self.x - self.x_f) / self.k - self.x_f @ self.A.mT - self.u_f @ self.B.mT
        return self.f_f, y

    def drift(self, x: torch.Tensor, f_x: torch.Tensor | None = None) -> torch.Tensor:
        """The identified drift ``A x + C_hat^T f(x)``, shape ``(B, n)``."""
        f_x = self.regressor(x) if f_x is None else f_x
        return x @ self.A.mT + (f_x.unsqueeze(1) @ self.C_hat).squeeze(1)
