"""The adaptive identifier of Section III: filters (4) and the regression (11)."""

from __future__ import annotations

import math

import torch
from torch import nn

from ..bases import Basis
from ..compile import internals, small
from ..utils import validation as check
from .input_gain import InputGainSet, InputRows, estimate_bounds


class Identifier(nn.Module):
    """Identifier model ``x' = A x + B u + C^T f(x) + eps`` (eq. (3)) with filters (4).

    Holds the estimate ``C_hat`` (a parameter of shape ``(B, p, n)``, updated by
    a :class:`~torchadp.optim.ParameterEstimationError` law, eq. (7)) and the
    states of the filters ``k z' + z = input`` (4), all starting at zero. It
    produces the sample of the linear regression (11),

    ``phi = f_f``,  ``y = x_f' - A x_f - B u_f = C^T f_f + eps_f``,

    that the law consumes, where ``x_f' = (x - x_f)/k`` (10) is the filtered
    derivative of ``x``. With a known state-dependent input gain ``g(x)`` in
    place of ``B`` (``x' = A x + g(x) u + C^T f(x)``), ``u_f`` is the filtered
    ``g(x) u`` (``n`` entries) and ``y = x_f' - A x_f - u_f``.

    **Discretisation.** Only samples of ``x`` are known, every ``dt``. Each
    filter is discretised exactly for an input held over the interval, and the
    inputs are the interval's trapezoidal means ``(x_n + x_{n+1})/2`` and
    ``(f_n + f_{n+1})/2``, the held control ``u_n``, and, for the filtered
    derivative, the increment ``(x_{n+1} - x_n)/dt``. Integrating the plant
    over the interval gives ``(x_{n+1} - x_n)/dt = A mean(x) + B u_n +
    C^T mean(f) + O(dt^2)``; because every term then passes through the same
    linear filter, (11) holds up to ``O(dt^2)`` and no step limit applies
    (``dt = k``, the paper's setting, is fine). Computing ``x_f'`` as
    ``(x - x_f)/k`` from a separately discretised ``x_f`` would leave an
    ``O(dt)`` error, and with ``x(0) != 0`` the zero initial filter would add
    a spurious ``x(0)/k`` term; the filtered increment has neither.

    **Filter start.** With ``filter_start="sample"`` (the default) the
    filtered derivative is the filtered increment above: the same as
    ``(x - x_f)/k`` with ``x_f`` started at the first measurement ``x(0)``,
    while ``x_f``, ``u_f``, ``f_f`` start at zero, so (11) holds from the first
    sample. ``filter_start="zero"`` is the paper read literally: every filter
    starts at zero and ``x_f' = (x - x_f)/k``, so for ``x(0) != 0`` the
    regression carries the spurious term ``exp(-t/k) x(0)/k`` for the first
    few ``k`` and the law takes it for data (``C_hat`` jumps away from ``C``);
    offered to compare with literal implementations of the paper.

    Parameters
    ----------
    A : array-like (n, n)
        Known linear part.
    B : array-like (n, m), or callable
        Known input matrix; or a known state-dependent input gain
        ``g: (B, n) -> (B, n, m)`` (a function or module of torch operations).
    regressor : Basis
        The regressor ``f: R^n -> R^p``.
    k : float
        Filter constant ``k > 0``.
    C0 : array-like (p, n) or (B, p, n), optional
        Initial estimate; zero by default (the paper's ``C_hat(0) = 0``).
    batch_size : int, default 1
        Number of independent runs ``B``.
    filter_start : {'sample', 'zero'}, default 'sample'
        How the filtered derivative starts (see *Filter start* above).
    input_set : InputGainSet, optional
        Learn the input matrix too, in this box around the nominal ``B`` (a
        constant one): see *Input gain* below.

    **Input gain.** Actuator gains are often known to perhaps 30%. With
    ``input_set`` the plant is ``x' = A x + B_true u + C^T f(x)`` with
    ``B_true = B + D^T`` unknown in the box, and the regression (11) formed
    with the nominal ``B`` is ``y = C^T f_f + D^T u_f``: linear in the joint
    estimate ``[C; D]``, whose regressor ``[f_f; u_f]`` the filters (4) give
    exactly for a held input. ``C_hat`` then has ``p + m`` rows (the
    regressor becomes :class:`~torchadp.model.input_gain.InputRows`: its last
    ``m`` features are zero, so ``C_hat^T f(x)`` reads the first ``p`` rows)
    and :meth:`input_matrix` gives ``B_hat = B + D_hat^T``, which the control
    uses in (18), (28) and the critic's HJB sample (certainty equivalence).
    The identifier law must project the estimate into the box:
    ``ParameterEstimationError([identifier.C_hat], gain, **identifier.bounds)``
    holds each entry of ``B_hat`` there, and :meth:`input_at_bound` tells
    the runs whose ``B_hat`` it holds on the box's boundary.
    """

    def __init__(self, A, B, regressor: Basis, k: float, C0=None, batch_size: int = 1,
                 filter_start: str = "sample", input_set: InputGainSet | None = None):
        super().__init__()
        if not isinstance(regressor, Basis):
            raise ValueError(f"regressor must be a Basis, got {type(regressor).__name__}")
        A = check.matrix("A", A, (None, None))
        n = A.shape[0]
        if A.shape != (n, n):
            raise ValueError(f"A must be square (n, n), got {tuple(A.shape)}")
        B, self.input_gain, m = check.input_gain("B", B, n, A)
        if input_set is not None:
            if not isinstance(input_set, InputGainSet):
                raise ValueError(f"input_set must be an InputGainSet or None, got "
                                 f"{type(input_set).__name__}")
            if B is None:
                raise ValueError("input_set learns a constant input matrix: give B as its "
                                 "nominal (n, m) matrix, not a callable")
            B_lower, B_upper = input_set.checked_for(B)
        if regressor.n_inputs != n:
            raise ValueError(f"regressor takes {regressor.n_inputs} inputs but the plant has "
                             f"n = {n} states (from A)")
        check.basis_follows("regressor", regressor, A)
        self.k = check.positive_float("k", k)
        if filter_start not in ("sample", "zero"):
            raise ValueError(f"filter_start must be 'sample' or 'zero', got {filter_start!r}")
        self.filter_start = filter_start
        bs = check.batch_size(batch_size)
        #: the features of the plant's own regressor (rows of C_hat before the input's)
        self.p_plant = regressor.n_features
        self.learns_input = input_set is not None
        if self.learns_input:
            regressor = InputRows(regressor, m)
        p = regressor.n_features
        self.n, self.m, self.p = n, m, p
        self.regressor = regressor
        self.register_buffer("A", A)
        self.register_buffer("B", B)  # None with a state-dependent input gain; else the nominal
        #: the law's entry bounds on the joint estimate (``{}`` without an input gain to learn)
        self.bounds = ({} if not self.learns_input else
                       estimate_bounds(self.p_plant, n, B, B_lower, B_upper))
        C0 = torch.zeros(p, n) if C0 is None else C0
        self.register_buffer("C0", check.batched("C0", C0, bs, (p, n), dtype=A.dtype,
                                                 device=A.device))
        self.C_hat = nn.Parameter(self.C0.clone(), requires_grad=False)
        for name, size in (("x", n), ("f_x", p), ("x_f", n), ("dx_f", n),
                           ("u_f", m if B is not None else n), ("f_f", p)):
            self.register_buffer(name, A.new_zeros(bs, size))

    @property
    def batch_size(self) -> int:
        return self.C_hat.shape[0]

    #: names of the buffers that change from sample to sample
    STATE = ("x", "f_x", "x_f", "dx_f", "u_f", "f_f")

    @torch.no_grad()
    def reset(self) -> None:
        """Put ``C_hat`` back to ``C0`` and the filters to zero, for a fresh run."""
        self.C_hat.copy_(self.C0)
        for name in self.STATE:
            getattr(self, name).zero_()

    @torch.no_grad()
    def start(self, x: torch.Tensor) -> None:
        """Take the first sample ``x`` ``(B, n)``; the filters start at zero."""
        self.x.copy_(x)
        self.f_x.copy_(self.regressor(x))
        for name in ("x_f", "dx_f", "u_f", "f_f"):
            getattr(self, name).zero_()

    def filters(self) -> tuple[torch.Tensor, ...]:
        """The filter state, in the order of :attr:`STATE`."""
        return tuple(getattr(self, name) for name in self.STATE)

    def filter_step(self, filters: tuple, x: torch.Tensor, u_held: torch.Tensor,
                    dt: float) -> tuple[torch.Tensor, ...]:
        """The filters (4) at the new sample ``x``, as a pure function of ``filters``.

        ``filters`` and the result are in the order of :attr:`STATE`;
        ``u_held`` was applied since the last sample.
        """
        x0, f0, x_f, dx_f, u_f, f_f = filters
        decay = math.exp(-dt / self.k)
        gain = -math.expm1(-dt / self.k)  # 1 - decay, exact for a held input
        f_x = self.regressor(x)
        if self.input_gain is not None:  # g(x) u over the interval: its trapezoidal mean
            g = (self.input_gain(x0) + self.input_gain(x)) * 0.5
            u_held = small.matmul(g, u_held.unsqueeze(-1)).squeeze(-1)
        return (x, f_x, x_f * decay + (x0 + x) * (0.5 * gain),
                dx_f * decay + (x - x0) * (gain / dt), u_f * decay + u_held * gain,
                f_f * decay + (f0 + f_x) * (0.5 * gain))

    @torch.no_grad()
    def update(self, x: torch.Tensor, u_held: torch.Tensor, dt: float) -> None:
        """Advance the filters (4) to the new sample ``x``; ``u_held`` was applied since the last."""
        internals.copy_all_(list(self.filters()),
                            list(self.filter_step(self.filters(), x, u_held, dt)))

    def regression(self, filters: tuple | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """The sample ``(phi, y) = (f_f, x_f' - A x_f - B u_f)`` of eq. (11).

        Of the current filters, or of ``filters`` (in the order of :attr:`STATE`).
        """
        x, _, x_f, dx_f, u_f, f_f = self.filters() if filters is None else filters
        if self.filter_start == "zero":
            dx_f = (x - x_f) / self.k
        input_f = u_f if self.input_gain is not None else small.linear(u_f, self.B)
        if self.learns_input:  # [f_f; u_f]: the filtered input into the input rows' place
            f_f = torch.cat([f_f[..., :self.p_plant], u_f], -1)
        return f_f, dx_f - small.linear(x_f, self.A) - input_f

    def input_matrix(self, x: torch.Tensor | None,
                     C_hat: torch.Tensor | None = None) -> torch.Tensor | None:
        """``g(x)``, shape ``(B, n, m)``, for a state-dependent input gain; None for a known ``B``.

        With an input gain learnt, ``B_hat = B + D_hat^T`` of ``C_hat`` (default:
        the module's own), ``(B, n, m)`` whatever ``x``.
        """
        if self.learns_input:
            C_hat = self.C_hat if C_hat is None else C_hat
            return self.B + C_hat[:, self.p_plant:].mT
        return None if self.input_gain is None else self.input_gain(x)

    @property
    def B_hat(self) -> torch.Tensor:
        """The input matrix the control uses, ``(B, n, m)``: learnt, or the known ``B``."""
        if self.learns_input:
            return self.input_matrix(None)
        if self.B is None:
            raise ValueError("this identifier has a state-dependent input gain g(x): "
                             "input_matrix(x) gives it")
        return self.B.expand(self.batch_size, *self.B.shape)

    def input_at_bound(self, C_hat: torch.Tensor | None = None) -> torch.Tensor:
        """Runs whose learnt ``B_hat`` has an entry on its box's boundary, ``(B,)`` of bool.

        The law's projection holds such an entry there (an entry known
        exactly, ``lower = upper``, does not count). False without an input gain to learn.
        """
        C_hat = self.C_hat if C_hat is None else C_hat
        if not self.learns_input:
            return torch.zeros(C_hat.shape[0], dtype=torch.bool, device=C_hat.device)
        D = C_hat[:, self.p_plant:]
        lower, upper = (self.bounds[k][self.p_plant:] for k in ("lower", "upper"))
        free = lower < upper
        return (((D <= lower) | (D >= upper)) & free).flatten(1).any(-1)

    def input_effect(self, u: torch.Tensor, input_matrix: torch.Tensor | None = None):
        """``B u``, or ``g(x) u`` with ``input_matrix = g(x)``, shape ``(B, n)``."""
        if input_matrix is None:
            return small.linear(u, self.B)
        return small.matmul(input_matrix, u.unsqueeze(-1)).squeeze(-1)

    def drift(self, x: torch.Tensor, f_x: torch.Tensor | None = None,
              C_hat: torch.Tensor | None = None) -> torch.Tensor:
        """The identified drift ``A x + C_hat^T f(x)``, shape ``(B, n)``.

        ``C_hat`` defaults to the module's own estimate.
        """
        f_x = self.regressor(x) if f_x is None else f_x
        C_hat = self.C_hat if C_hat is None else C_hat
        return small.linear(x, self.A) + small.matmul(f_x.unsqueeze(1), C_hat).squeeze(1)
