"""The parameter-estimation-error adaptive law, eqs. (5)-(7) and (34)-(38)."""

from __future__ import annotations

import functools
import math

import torch

from ..compile import small
from ..utils.validation import positive_float
from .base import AdaptiveLaw, eigenvalue_range, positive_gain, regression_sample, where_update
from .base import matrix as _matrix
from .discretize import foh_coefficients
from .off_trajectory import OffTrajectorySamples

__all__ = ["ParameterEstimationError", "law_step", "least_squares_step",
           "recursive_least_squares_step", "prediction_residual_of",
           "regression_sample", "regressor_filter_step", "eigenvalue_range"]


def _rank_two(sample0, sample1, c0, c1, p, extra=None):
    """``U (B, p, 2)``, ``V (B, 2, p + n)`` with ``U V = c0 prod(sample0) + c1 prod(sample1)``.

    With ``extra`` samples ``(B, N, p + n)`` held over the interval, ``N`` more
    columns and rows add ``(c0 + c1) mean_j prod(extra_j)`` (the exact weight
    of a held input).
    """
    w = _sample_weights(c0, c1, extra)
    U = torch.stack([sample0[:, :p], sample1[:, :p]], dim=-1)
    V = torch.stack([sample0 * w[0], sample1 * w[1]], dim=-2)
    if extra is not None:
        U = torch.cat([U, extra[..., :p].mT], -1)
        V = torch.cat([V, extra * w[2]], -2)
    return U, V


def _sample_weights(c0, c1, extra=None):
    """The weights of :func:`_rank_two`'s columns, a list of floats."""
    if extra is None:
        return [c0, c1]
    return [c0, c1] + [(c0 + c1) / extra.shape[1]] * extra.shape[1]


def regressor_filter_step(PQ, sample0, sample1, decay, c0, c1, unrolled=False, extra=None):
    """Exact step of the filtered regressor matrices, eqs. (5) and (34).

    ``P' = -ell P + phi phi^T`` and ``Q' = -ell Q + phi y^T``, packed as
    ``PQ = [P | Q]`` of shape ``(B, p, p + n)``, with the products linear
    between two samples (``sample0``, ``sample1``: :func:`regression_sample`
    at each end). The coefficients come from
    :func:`torchadp.optim.discretize.foh_coefficients` with rate ``ell``.
    ``unrolled``: the rank-two update as a broadcast sum, as it always is inside a
    graph being built: one pass over ``PQ``, where MKL's ``baddbmm`` there copies,
    scales and updates it in three (at ``p = 528``: 105 against 230 us compiled).
    ``extra``: samples held over the interval (see :func:`_rank_two`).
    """
    U, V = _rank_two(sample0, sample1, c0, c1, PQ.shape[1], extra)
    if unrolled or small.compiling():
        return PQ * decay + small.outer_sum(U, V)
    return torch.baddbmm(PQ, U, V, beta=decay)


def positive_definite_unrolled(S):
    """Whether each symmetric ``S (B, p, p)`` is positive definite, ``(B,)`` of bool.

    All pivots of Gaussian elimination without pivoting are positive exactly
    when ``S`` is (they are the ratios of its leading principal minors); the
    elementwise counterpart of ``cholesky_ex(S).info == 0`` for a compiled loop.
    """
    p = S.shape[-1]
    rows = list(S.unbind(-2))
    ok = torch.ones(S.shape[0], dtype=torch.bool, device=S.device)
    for i in range(p):
        pivot = rows[i][:, i]
        ok = ok & (pivot > 0)
        for j in range(i + 1, p):
            rows[j] = rows[j] - (rows[j][:, i] / pivot)[:, None] * rows[i]
    return ok


def krylov_step(matvec, r, h, dim, memo=False):
    """``h (I + 2hS/3 + (hS)^2/6)^-1 (I + hS/6) r`` in a Krylov space of ``S`` of size ``dim``.

    The rational function of :func:`law_step` applied to each column of
    ``r (B, p, q)`` through ``dim`` steps of Lanczos (with full
    reorthogonalisation) on the symmetric positive semi-definite ``S``, given
    by ``matvec(V) = S V`` for ``V (B, p, q)``: ``dim + 1`` products with
    ``S`` and no ``p x p`` solve, so ``O(dim p^2)`` per step where the dense
    step is ``O(p^3)``. The function is bounded by 1 on the spectrum of ``S``
    and the Lanczos tridiagonal's eigenvalues lie inside it, so the step stays
    L-stable at any ``dim``; with ``dim >= p`` (or once the Krylov space is
    exhausted) it is the dense step up to rounding.

    ``memo=True``: also the space, ``{'basis', 'images'}``, each ``(B q, dim,
    p)``: its orthonormal basis and the products ``S v`` of its vectors, as
    rows (for :func:`krylov_correction`).
    """
    tiny = torch.finfo(r.dtype).tiny
    B, p, q = r.shape

    def columns(x):  # (B, p, q) -> (B q, p, 1): one Krylov space per column of r
        return x.mT.reshape(B * q, p, 1)

    beta0 = r.norm(dim=1, keepdim=True)  # (B, 1, q)
    v = r / beta0.clamp_min(tiny)
    basis = columns(v).mT  # the basis as rows, (B q, j + 1, p)
    alphas, betas, images = [], [], []
    scale = None
    for j in range(dim):
        w = matvec(v)
        if memo:
            images.append(columns(w).mT)
        if j == dim - 1:
            alphas.append((w * v).sum(1, keepdim=True))
            break
        # full reorthogonalisation, twice; the first pass's last coefficient is v_j^T w
        w_c = columns(w)
        coefficients = torch.bmm(basis, w_c)
        a = coefficients[:, -1].reshape(B, 1, q)
        alphas.append(a)
        w_c = torch.baddbmm(w_c, basis.mT, coefficients, alpha=-1)
        w_c = torch.baddbmm(w_c, basis.mT, torch.bmm(basis, w_c), alpha=-1)
        w = w_c.reshape(B, q, p).mT
        b = w.norm(dim=1, keepdim=True)
        scale = a.abs() if scale is None else torch.maximum(scale, a.abs())
        ok = (b > 1e-10 * scale).to(b.dtype)  # 0: the space is exhausted, no more directions
        betas.append(b * ok)
        v = w * (ok / b.clamp_min(tiny))
        basis = torch.cat([basis, columns(v).mT], dim=1)
    k = len(alphas)
    T = torch.diag_embed(torch.cat(alphas, 1).mT)  # (B, q, k, k)
    if k > 1:
        off = torch.cat(betas, 1).mT
        T = T + torch.diag_embed(off, 1) + torch.diag_embed(off, -1)
    y = _rational_solve(h * T, torch.eye(k, 1, dtype=r.dtype, device=r.device))  # (B, q, k, 1)
    y = (y * beta0.mT.unsqueeze(-1)).reshape(B * q, k, 1)
    step = h * torch.bmm(basis[:, :k].mT, y).reshape(B, q, p).mT  # (B, p, q)
    return (step, {"basis": basis[:, :k], "images": torch.cat(images, 1)}) if memo else step


def krylov_correction(memo, S_times, S_change, r, directions, h, depth=1):
    """:func:`krylov_step` for ``S' = S + E``, ``E`` of low rank, from the space ``memo`` built for ``S``.

    The online loop's corrector (:class:`~torchadp.runtime.step.OnlineStep`) steps
    with the operator of its predictor changed by the new sample alone: the
    space the predictor built (``memo`` of :func:`krylov_step`) is widened by
    ``directions (B, p, g)``, which span the ranges of ``E`` and of the change
    of ``b``, so they hold the new residual ``r (B, p, q)`` with it. The
    step is the Galerkin one, ``h Z f(hT) Z^T r`` with ``T = Z^T S' Z`` over
    the widened orthonormal ``Z``: bounded by 1 on the spectrum of ``S'`` (the
    eigenvalues of ``T`` lie inside it), so L-stable, and zero where ``r`` is.
    ``depth``: the widening's Krylov degrees on ``directions``, one product
    ``S_times(V) = S' V`` each (of the ``g`` new vectors of each column of
    ``r``), rather than the ``dim + 1`` of a space of its own;
    ``S_change(V) = E V`` is cheap.
    """
    B, p, q = r.shape
    Z0, images = memo["basis"], memo["images"]
    k, g = Z0.shape[1], directions.shape[-1]

    def rows(X, c):  # (B, p, q c) -> (B q, c, p)
        return X.mT.reshape(B * q, c, p)

    def cols(R, c):  # the inverse of rows
        return R.reshape(B, q * c, p).mT

    Z = Z0
    SZ = [images + rows(S_change(cols(Z0, k)), k)]
    G = directions.mT.unsqueeze(1).expand(B, q, g, p).reshape(B * q, g, p)
    for _ in range(depth):
        for i in range(g):  # Gram-Schmidt against the space and the new vectors before, twice
            x = G[:, i:i + 1]
            size = x.norm(dim=-1, keepdim=True)
            for _ in range(2):
                x = x - torch.bmm(torch.bmm(x, Z.mT), Z)
            n = x.norm(dim=-1, keepdim=True)
            ok = (n > 1e-8 * size).to(n.dtype)  # 0: already in the space
            Z = torch.cat([Z, x * (ok / n.clamp_min(torch.finfo(n.dtype).tiny))], 1)
        G = rows(S_times(cols(Z[:, -g:], g)), g)
        SZ.append(G)
    SZ = torch.cat(SZ, 1)
    T = torch.bmm(Z, SZ.mT)
    hT = (T + T.mT) * (0.5 * h)  # S' is symmetric: T is, up to rounding
    y = _rational_solve(hT, torch.bmm(Z, rows(r, 1).mT))  # of r's coordinates, (B q, k, 1)
    return h * cols(torch.bmm(Z.mT, y).mT, 1)


def _rational_solve(hT, c):
    """``(I + 2hT/3 + (hT)^2/6)^-1 (I + hT/6) c``: :func:`law_step`'s rational function of a
    Krylov space's small symmetric ``hT (..., k, k)``, applied to ``c (..., k, 1)``."""
    eye = torch.eye(hT.shape[-1], dtype=hT.dtype, device=hT.device)
    D = eye + hT * (2 / 3) + hT @ hT * (1 / 6)
    return torch.linalg.solve_ex(D, c + hT @ c * (1 / 6))[0]


def law_step(theta, P, Q, gain, dt, unrolled=False, krylov_dim=None, matvec=None):
    """One step of the law ``theta' = -Gamma (P theta - Q)``, eqs. (7) and (38).

    With ``Gamma = L L^T`` and ``theta = L z`` the law is ``z' = -S z + b``,
    ``S = L^T P L`` symmetric positive semi-definite, ``b = L^T Q`` (for a
    scalar gain ``g``: ``z = theta``, ``S = g P``, ``b = g Q``). With ``P`` and
    ``Q`` held over the step its exact solution is
    ``z + h phi(hS) (b - S z)``, ``phi(x) = (1 - exp(-x)) / x``. We use the
    (1, 2) Padé approximant ``exp(-x) ~ (1 - x/3) / (1 + 2x/3 + x^2/6)``, so

    ``z_new = z + h (I + 2hS/3 + (hS)^2/6)^-1 (I + hS/6) (b - S z)``:

    third-order accurate in ``h`` for the slow modes and L-stable, so stiff
    modes (``h lambda(S) >> 1``) go straight to the least-squares estimate and
    no step size is unstable; an unexcited direction (``S = 0``) moves by
    ``h b`` only. One batched linear solve per step, not an eigendecomposition
    (which LAPACK runs matrix by matrix).

    Parameters
    ----------
    theta : Tensor (B, p, n)
    P : Tensor (B, p, p)
    Q : Tensor (B, p, n)
    gain : float, Tensor (B, 1, 1) or Tensor (p, p)
        ``Gamma``: a positive scalar, one per run, or the lower Cholesky factor
        ``L`` of a symmetric positive definite matrix.
    dt : float
    unrolled : bool, default False
        Solve with :func:`torchadp.compile.small.solve_unrolled` (for a compiled loop, small ``p``)
        instead of ``torch.linalg.solve_ex``.
    krylov_dim : int, optional
        Apply the step's rational function in a Krylov space of this size
        (:func:`krylov_step`, ``O(krylov_dim p^2)``) instead of the dense
        ``O(p^3)`` solve; used when smaller than ``p``.
    matvec : callable, optional
        ``V -> P V`` for the Krylov step, where ``P`` is not formed (then ``P``
        may be None).

    Returns
    -------
    Tensor (B, p, n)
    """
    factor = isinstance(gain, torch.Tensor) and gain.ndim == 2
    if krylov_dim is not None and krylov_dim < Q.shape[-2] and not unrolled:
        return _krylov_law_step(theta, Q, gain, dt, krylov_dim,
                                matvec or (lambda V: small.symmetric_product(P, V)))
    if factor:
        S = gain.mT @ P @ gain
        z = (torch.linalg.solve_triangular(gain, theta, upper=False) if not unrolled
             else small.solve_unrolled(gain.expand(theta.shape[0], -1, -1), theta))
        b = gain.mT @ Q
    else:
        S, z, b = gain * P, theta, gain * Q
    hS = dt * S
    eye = torch.eye(S.shape[-1], dtype=S.dtype, device=S.device)
    if unrolled:  # products as broadcast sums, which a compiled graph fuses with the rest
        D = eye + hS * (2 / 3) + small.matmul(hS, hS) * (1 / 6)
        r = b - small.matmul(S, z)
        step = small.solve_unrolled(D, r + small.matmul(hS, r) * (1 / 6))
    else:
        D = torch.baddbmm(torch.add(eye, hS, alpha=2 / 3), hS, hS, alpha=1 / 6)
        r = torch.baddbmm(b, S, z, alpha=-1)
        step = torch.linalg.solve_ex(D, torch.baddbmm(r, hS, r, alpha=1 / 6))[0]
    z = torch.add(z, step, alpha=dt)
    return gain @ z if factor else z


def least_squares_step(theta, P, Q, gain, dt, floor, unrolled=False):
    """One implicit-Euler step of the least-squares form ``theta' = -g (P + delta I)^-1 (P theta - Q)``.

    ``delta = floor tr(P) / p``:
    ``((1 + h g) P + delta I) theta_new = (P + delta I) theta + h g Q``. In an
    eigendirection of ``P`` with eigenvalue ``lambda`` the error to the
    least-squares estimate shrinks by ``(lambda + delta) / ((1 + h g) lambda +
    delta)`` a step: ``1 / (1 + h g)`` wherever ``lambda >> delta``, 1 where the
    direction is not excited (it keeps its value). ``gain``: a float or
    ``(B, 1, 1)``. Before any data (``P = 0``) ``theta`` stays.

    Parameters
    ----------
    theta, P, Q : Tensor (B, p, n), (B, p, p), (B, p, n)
    gain : float or Tensor (B, 1, 1)
    dt : float
    floor : float
        ``delta`` relative to the mean eigenvalue ``tr(P) / p``.
    unrolled : bool, default False
        Solve with :func:`torchadp.compile.small.solve_unrolled` (a compiled loop, small ``p``).
    """
    p = P.shape[-1]
    eye = torch.eye(p, dtype=P.dtype, device=P.device)
    trace = P.diagonal(dim1=-2, dim2=-1).sum(-1)[:, None, None]
    tiny = torch.finfo(P.dtype).tiny
    delta = (trace * (floor / p)).clamp(min=tiny)  # (B, 1, 1); at P = 0, theta_new = theta
    hg = gain * dt
    Pd = P + delta * eye
    M = Pd + hg * P
    rhs = (small.matmul(Pd, theta) if unrolled else torch.bmm(Pd, theta)) + hg * Q
    if unrolled:
        return small.solve_unrolled(M, rhs)
    return torch.linalg.solve_ex(M, rhs)[0]


def recursive_least_squares_step(inverse, estimate, regulariser, anchor, turn, theta, U,
                                  weights, targets, trace, floor, decay, unrolled=False):
    """One sample of the least-squares form's estimate by recursive least squares, ``O(p^2)``.

    Keeps ``R = (P + D)^-1`` and the regularised least-squares estimate
    ``Z = R b`` through the filter step of :func:`regressor_filter_step`,
    ``P_new = decay P + U diag(weights) U^T`` and ``Q_new = decay Q + U
    diag(weights) targets``, by the Woodbury identity: ``O(p^2 g)`` for ``g``
    columns, where a solve with ``P + delta I`` is ``O(p^3)``. A run whose
    regulariser is zero (no data yet, or restarted) starts afresh from
    ``D = delta_0 I``, ``Z = theta``, with ``delta_0 = floor tr(P_1) / (p (1 -
    decay))``: the level of ``delta = floor tr(P) / p`` were the first
    sample's product to last; its ``inverse`` must then be ``I`` (as
    :meth:`ParameterEstimationError.initial_state` and ``restart_state`` leave
    it). The diagonal regulariser ``D`` (``regulariser
    (B, p)``) forgets with ``P``, so it stays that multiple of ``I`` (and a
    direction ``P`` does not excite keeps its value, as in
    :func:`least_squares_step`) until ``delta`` outgrows it; from then on it
    is topped up to ``delta`` one coordinate a sample, in turn (``turn
    (B,)``): a pseudo-observation ``theta_i = theta_hat_i`` of that weight.
    At its turn a coordinate's whole regulariser is anchored anew at the
    estimate's value (``anchor``), so ``b = Q + D theta_a`` with ``theta_a``
    the estimate at most ``p`` samples ago: the estimate goes on towards the
    least-squares one in a direction excited below ``delta``, as the dense
    step's does, where a ridge held at ``theta(0)`` would shrink it there.

    Parameters
    ----------
    inverse, estimate, regulariser, anchor, turn : Tensor (B, p, p), (B, p, n), (B, p), (B, p, n), (B,)
        ``R``, ``Z``, ``D``'s diagonal, its anchor ``theta_a`` and the coordinate
        to top up, before the sample.
    theta : Tensor (B, p, n)
        The law's estimate, the pseudo-observations' value.
    U, weights, targets : Tensor (B, p, g), (g,) or (B, g), (B, g, n)
        The filter step's regressor columns, their weights and targets.
    trace : Tensor (B,)
        ``tr(P_new)``.
    floor, decay : float
        ``delta`` relative to ``tr(P) / p``; the filters' decay over the interval.
    unrolled : bool, default False
        The small solve written out (:func:`torchadp.compile.small.solve_unrolled`).

    Returns
    -------
    (inverse, estimate, regulariser, anchor, turn) after the sample.
    """
    B, p, n = estimate.shape
    graph = unrolled or small.compiling()
    target = trace * (floor / p)
    fresh = regulariser.amax(-1) <= 0
    # a fresh run starts at the level of P's steady state were this sample's product to
    # last, tr(P_1) / (1 - decay): a multiple of I that forgets with P, so D stays
    # isotropic (and a direction the data do not excite keeps its value) until the
    # trace outgrows it; a diagonal topped up in turn would couple that direction to the
    # excited ones while it grows
    delta = torch.where(target > 0, target / (1 - decay), torch.ones_like(target))
    # a fresh run's R is I (initial_state, restart_state), so its prior (delta_0 I)^-1 is R
    # scaled as the prior R / decay of a run under way is: no p x p identity is formed
    scale = torch.where(fresh, 1 / delta, torch.full_like(delta, 1 / decay))[:, None, None]
    i = turn.long()
    e = (torch.arange(p, device=U.device) == i[:, None]).to(U.dtype)  # (B, p): coordinate i
    d_i = (regulariser * e).sum(-1)
    top_up = torch.where(fresh, torch.zeros_like(target), (target - decay * d_i).clamp(min=0))
    Z = torch.where(fresh[:, None, None], theta, estimate)
    columns = torch.cat([U, e.unsqueeze(-1)], -1)  # (B, p, g + 1)
    w = torch.stack([torch.full_like(top_up, c) for c in weights] + [top_up], -1)
    y = torch.cat([targets, (theta * e.unsqueeze(-1)).sum(1, keepdim=True)], 1)
    # G = R~ [U, e_i] of the prior R~ = (decay (P + D))^-1 = R / decay
    column_i = inverse.gather(-1, i.view(B, 1, 1).expand(B, p, 1))
    G = torch.cat([small.symmetric_product(inverse, U), column_i], -1) * scale
    S = small.matmul(columns.mT, G)
    k = S.shape[-1]
    H = torch.eye(k, dtype=U.dtype, device=U.device) + w.unsqueeze(-1) * S
    W = torch.diag_embed(w)
    X = small.solve_unrolled(H, W) if graph else torch.linalg.solve_ex(H, W)[0]
    X = (X + X.mT) * 0.5  # (C^-1 + S)^-1, symmetric
    GX = small.matmul(G, X)
    # R_new = R~ - G X G^T, kept exactly symmetric: the rounding's skew part otherwise
    # accumulates (on 264 random features over 3 s, R was 10% off (P + D)^-1 and the
    # fit's residual 100 times larger)
    if graph:  # one pass: R~ - M M^T, M = G L with L L^T = X, sums of the same products;
        # M^T (k, p) is formed, so the pass reads its rows contiguously
        Mt = small.matmul(small.psd_factor_unrolled(X).mT, G.mT)
        new_inverse = inverse * scale - small.outer_sum(Mt.mT, Mt)
    else:
        new_inverse = torch.baddbmm(inverse * scale, GX, G.mT, alpha=-1)
        new_inverse = (new_inverse + new_inverse.mT) * 0.5
    new_estimate = Z + small.matmul(GX, y - small.matmul(columns.mT, Z))
    # coordinate i's regulariser (decay d_i) anchored anew at theta_i: b moves by decay d_i
    # (theta_i - anchor_i) in row i, Z by R_new e_i times that, R_new e_i = G_i~ - G X G_i^T
    row_i = G.gather(1, i.view(B, 1, 1).expand(B, 1, k))  # (B, 1, k)
    R_e_i = G[..., -1:] - small.matmul(GX, row_i.mT)
    shift = (y[:, -1:] - (anchor * e.unsqueeze(-1)).sum(1, keepdim=True)) * (
        decay * torch.where(fresh, torch.zeros_like(d_i), d_i))[:, None, None]
    new_estimate = new_estimate + R_e_i * shift
    new_anchor = torch.where(fresh[:, None, None], theta,
                             anchor + e.unsqueeze(-1) * (y[:, -1:] - anchor))
    new_regulariser = torch.where(fresh[:, None], (delta * (target > 0))[:, None].expand(B, p),
                                  regulariser * decay + top_up[:, None] * e)
    new_turn = torch.where(fresh, torch.zeros_like(turn), torch.remainder(turn + 1, p))
    return new_inverse, new_estimate, new_regulariser, new_anchor, new_turn


def _in_gain_coordinates(gain):
    """``(to_z, to_b, S_of, back)`` of the law in the coordinates ``theta = L z`` of :func:`law_step`.

    ``S_of(P_times)``: ``V -> S V`` from ``V -> P V``, ``S = L^T P L`` never formed.
    """
    if isinstance(gain, torch.Tensor) and gain.ndim == 2:
        return (lambda theta: torch.linalg.solve_triangular(gain, theta, upper=False),
                lambda Q: gain.mT @ Q, lambda P_times: lambda V: gain.mT @ P_times(gain @ V),
                lambda z: gain @ z)
    return (lambda theta: theta, lambda Q: gain * Q,
            lambda P_times: lambda V: P_times(V) * gain, lambda z: z)


def _krylov_law_step(theta, Q, gain, dt, dim, P_times, memo=False):
    """:func:`law_step` in a Krylov space (:func:`krylov_step`); ``memo``: also the space and
    the residual ``b - S z`` (for :func:`_krylov_law_correction`)."""
    to_z, to_b, S_of, back = _in_gain_coordinates(gain)
    S_times, z, b = S_of(P_times), to_z(theta), to_b(Q)
    r = b - S_times(z)
    if not memo:
        return back(z + krylov_step(S_times, r, dt, dim))
    step, space = krylov_step(S_times, r, dt, dim, memo=True)
    return back(z + step), {**space, "r": r}


def _krylov_law_correction(theta, gain, dt, memo, P_times, P_change, Q_change, directions,
                           depth=None):
    """:func:`law_step` with ``P``, ``Q`` from the space of its step with ``P - P_change``, ``Q - Q_change``.

    ``memo``: of :func:`_krylov_law_step` with those; ``P_change(V)``: the
    change of ``P V``, of low rank; ``directions (B, p, g)`` span its range and
    ``Q_change``'s (:func:`krylov_correction`, of ``depth``; None:
    :data:`CORRECTOR_DEPTH`).
    """
    to_z, to_b, S_of, back = _in_gain_coordinates(gain)
    z, S_change = to_z(theta), S_of(P_change)
    # the new residual from the old one: b - S z changes by the change of b less E z
    r = memo["r"] + to_b(Q_change) - S_change(z)
    return back(z + krylov_correction(memo, S_of(P_times), S_change, r, to_b(directions), dt,
                                      CORRECTOR_DEPTH if depth is None else depth))


class ParameterEstimationError(AdaptiveLaw):
    r"""Parameter-estimation-error law for ``y = theta^T phi + error``.

    A non-gradient optimizer (like gpytorch's ``NGD``): ``step`` takes the
    regressor ``phi`` and the target ``y`` of one sample, not a loss. Its state
    holds the filtered regressor matrices

    .. math::
        P' = -\ell P + \phi \phi^T, \qquad Q' = -\ell Q + \phi y^T,
        \qquad P(0) = Q(0) = 0,

    the parameter estimation error :math:`M = P\hat\theta - Q` and the law
    :math:`\hat\theta' = -\Gamma M`. One class serves both estimators of the
    paper:

    * identifier, eqs. (5)-(7): ``theta = C_hat (p x n)``, ``phi = f_f``,
      ``y = (x - x_f)/k - A x_f - B u_f`` (see :class:`~torchadp.Identifier`);
    * critic, eqs. (34)-(38): ``theta = W_hat (l)``, ``phi = Xi``,
      ``y = -Theta`` (so ``Q = -Q_2`` of the paper and ``M = M_2``).

    When ``y = theta^T phi`` exactly, ``M = -P (theta - theta_hat)``
    (eqs. (12), (37)), and the error decays as fast as
    ``Gamma lambda_min(P)`` allows (Lemmas 2, 3).

    **Discretisation.** Between samples the products ``phi phi^T`` and
    ``phi y^T`` are linear (first-order hold) and ``P``, ``Q`` are integrated
    exactly (see :mod:`torchadp.optim.discretize`). Both use the same weights, so
    when ``y = theta^T phi`` holds at the samples, ``Q = P theta`` holds exactly
    and (12) carries over to the discrete filters. The law is then integrated
    with ``P``, ``Q`` held at their mean over the interval (the mean of their
    values at its ends: second order in ``dt`` where they change, where the
    end values would be first) by an L-stable third-order rational
    approximation of its exact solution (:func:`law_step`).
    With ``Gamma lambda_max(P)`` about 3e4 (the paper's example), explicit Euler
    would need ``dt < 6e-5``; this step is stable for any ``dt``.

    Parameters
    ----------
    params : iterable
        Exactly one tensor, the estimate ``theta_hat``: shape ``(B, p, n)``, or
        ``(B, p)`` for a vector parameter (then ``y`` is ``(B,)``).
    gain : float, sequence of B floats, or Tensor (p, p)
        Learning gain ``Gamma``: a positive scalar, one positive scalar per run
        (a 1-D tensor or list of length ``B``: a gain sweep in one batched
        loop), or a symmetric positive definite matrix.
    ell : float, default 1.0
        Forgetting rate ``ell > 0`` of the filtered matrices.
    lower, upper : float or Tensor, optional
        Box projection of the estimate after each step (broadcast against it),
        e.g. to keep a critic's weights in an admissible set. None: unbounded.
    off_trajectory : OffTrajectorySamples, optional
        For a critic: HJB samples (33) at errors off the trajectory, added to
        ``P``, ``Q`` at every sample (:class:`~torchadp.OffTrajectorySamples`;
        the online loop evaluates them with the identified model and passes
        them to the interval function as ``extra``). The law's state then also
        holds the error ``scale`` each run has seen and the sample count
        ``draws`` the points are drawn by.
    krylov_dim : int, 'auto' or None, default 'auto'
        Size of the Krylov space in which the law's step is applied
        (:func:`krylov_step`): ``O(krylov_dim p^2)`` per step instead of the
        dense solve's ``O(p^3)``, for large ``p`` (a critic of a 32-state plant
        has ``p = 528``). ``'auto'``: :data:`KRYLOV_DIM` from
        ``p >`` :data:`KRYLOV_ABOVE` on, dense below; None: always dense.
        In the online loop the critic's corrector steps in its predictor's
        space widened by the new sample instead (:meth:`predictor_corrector`).
    least_squares : float or None, default None
        The law in its least-squares form: the gain scaled by the information,
        ``Gamma = gain (P + delta I)^-1`` with ``delta = least_squares tr(P) / p``,
        so that every direction excited above ``delta`` converges at the rate
        ``gain`` (1/s) whatever its ``lambda(P)``, where the scalar gain's rate
        is ``gain lambda``. For regressors with many nearly collinear features
        (a generic basis over several states), where ``lambda_min(P) /
        lambda_max(P)`` is 1e-8 and the scalar law never reaches those
        directions. ``gain`` must be a scalar or one per run (``krylov_dim``
        does not apply). None: the paper's law.
    recursive : bool or 'auto', default 'auto'
        The least-squares form's step. False: implicit Euler,
        ``((1 + h gain) P + delta I) theta_new = (P + delta I) theta + h gain Q``
        (:func:`least_squares_step`), one dense ``p x p`` solve a sample,
        ``O(p^3)``. True: recursive least squares
        (:func:`recursive_least_squares_step`), ``O(p^2)``: the state also
        holds ``R = (P + D)^-1`` and the regularised estimate ``Z = R (Q +
        D theta)``, kept through each sample by the Woodbury identity, and
        ``theta' = -gain (theta - Z)`` is integrated exactly. ``D`` is a
        multiple of ``I`` from the first sample on, at the steady level
        ``delta / (1 - exp(-ell h))``, forgetting with ``P``; once below
        ``delta`` it is topped up one coordinate a sample. Its anchor
        ``theta_a`` is renewed at the estimate one coordinate a sample, so
        ``Z`` is the least-squares estimate regularised towards the estimate
        of the last ``p`` samples, and the estimate goes on to the
        least-squares one where the data excite a direction below ``delta``,
        as the dense step's does (on a 6-weight test the two end 1e-13
        apart). A direction the data never excite keeps its value to about
        1e-4 of the estimate (the anchor mixes ``p`` samples' values).
        ``'auto'``: recursive for more than :data:`RECURSIVE_ABOVE` rows.

    Examples
    --------
    >>> import math, torch
    >>> theta = torch.zeros(1, 2, 1)
    >>> law = ParameterEstimationError([theta], gain=100.0)
    >>> for i in range(2001):
    ...     t = i * 1e-3
    ...     phi = torch.tensor([[math.sin(t), math.cos(3 * t)]])
    ...     law.step(phi, phi @ torch.tensor([[2.0], [-1.0]]), dt=1e-3)
    >>> theta.squeeze().round(decimals=2).tolist()
    [2.0, -1.0]
    """

    def __init__(self, params, gain, ell: float = 1.0, lower=None, upper=None,
                 krylov_dim="auto", off_trajectory=None, least_squares: float | None = None,
                 recursive="auto"):
        if isinstance(ell, bool) or not (isinstance(ell, (int, float)) and math.isfinite(ell)
                                         and ell > 0):
            raise ValueError(f"ell must be a finite number > 0, got {ell!r}")
        params = list(params)
        if least_squares is not None:
            least_squares = positive_float("least_squares", least_squares)
            if isinstance(gain, torch.Tensor) and gain.ndim == 2:
                raise ValueError("gain must be a scalar or one per run with least_squares, got "
                                 "a matrix")
            krylov_dim = None  # the form's steps solve their own systems
        if not (recursive == "auto" or isinstance(recursive, bool)):
            raise ValueError(f"recursive must be True, False or 'auto', got {recursive!r}")
        if recursive is True and least_squares is None:
            raise ValueError("recursive=True is a step of the least-squares form: give "
                             "least_squares too")
        super().__init__(params, dict(gain=gain, ell=float(ell), lower=lower, upper=upper,
                                      krylov_dim=krylov_dim, least_squares=least_squares))
        theta = self.estimate
        if recursive == "auto":
            recursive = least_squares is not None and theta.shape[1] > RECURSIVE_ABOVE
        self.param_groups[0]["recursive"] = bool(recursive and least_squares is not None)
        self._gain = self._checked_gain(gain, theta)
        if krylov_dim == "auto":
            krylov_dim = KRYLOV_DIM if theta.shape[1] > KRYLOV_ABOVE else None
        if krylov_dim is not None and (isinstance(krylov_dim, bool) or not isinstance(
                krylov_dim, int) or krylov_dim < 1):
            raise ValueError(f"krylov_dim must be a positive integer, 'auto' or None, got "
                             f"{krylov_dim!r}")
        self.param_groups[0]["krylov_dim"] = krylov_dim
        self._coefficients = (None, None)
        if off_trajectory is not None:
            if not isinstance(off_trajectory, OffTrajectorySamples):
                raise ValueError(f"off_trajectory must be an OffTrajectorySamples or None, got "
                                 f"{type(off_trajectory).__name__}")
            if theta.ndim != 2:
                raise ValueError("off_trajectory is for a critic's weight vector (B, l), got an "
                                 f"estimate of shape {tuple(theta.shape)}")
        self.off_trajectory = off_trajectory
        self._set_state_keys()

    #: ``YY``: the targets' energy filtered as ``P``, ``Q`` are, ``int e^(-ell (t - s)) |y|^2``
    #: (``(B,)``; :meth:`prediction_residual`)
    STATE = ("PQ", "sample", "YY")

    def _set_state_keys(self):
        """:attr:`STATE` with the off-trajectory samples' and the recursive step's keys."""
        self.STATE = (ParameterEstimationError.STATE
                      + (("scale", "draws") if self.off_trajectory is not None else ())
                      + (RECURSIVE_STATE if self.param_groups[0].get("recursive") else ()))

    @staticmethod
    def _checked_gain(gain, like):
        """The gain as law_step takes it: a float, ``(B, 1, 1)`` per run, or a Cholesky factor."""
        p = like.shape[1]
        G = gain if isinstance(gain, (int, float)) else torch.as_tensor(gain)
        if isinstance(gain, (int, float)) or G.ndim == 1:
            return positive_gain("gain", gain, like)
        G = torch.as_tensor(gain, dtype=like.dtype, device=like.device)
        if G.shape != (p, p) or not torch.isfinite(G).all():
            raise ValueError(f"gain must be a positive scalar or a finite ({p}, {p}) matrix, "
                             f"got shape {tuple(G.shape)}")
        if not torch.allclose(G, G.mT):
            raise ValueError("gain must be symmetric positive definite, got a non-symmetric matrix")
        L, info = torch.linalg.cholesky_ex(G)
        if info.item() != 0:
            raise ValueError("gain must be symmetric positive definite, got a matrix that is not")
        return L

    def initial_state(self, sample):
        """``P = Q = 0`` at the first sample."""
        theta = _matrix(self.estimate)
        p = theta.shape[1]
        state = {"PQ": sample.new_zeros(sample.shape[0], p, p + theta.shape[2]),
                 "sample": sample, "YY": sample.new_zeros(sample.shape[0])}
        if self.off_trajectory is not None:
            state.update(scale=sample.new_zeros(sample.shape[0]),
                         draws=sample.new_zeros(sample.shape[0]))
        if self.param_groups[0].get("recursive"):  # a zero regulariser: the first step starts it
            B = sample.shape[0]
            state.update(inverse=_identities(B, p, sample), ls_estimate=torch.zeros_like(theta),
                         regulariser=sample.new_zeros(B, p), anchor=torch.zeros_like(theta),
                         turn=sample.new_zeros(B))
        return state

    def filtered_matrices(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``(P, Q)`` of eqs. (5)/(34), shapes ``(B, p, p)`` and ``(B, p, n)`` (zero before a step).

        For a vector estimate ``Q`` is ``(B, p, 1)``. These are views of the
        packed state ``PQ = [P | Q]``.
        """
        theta = _matrix(self.estimate)
        p = theta.shape[1]
        PQ = self._state().get("PQ")
        if PQ is None:
            PQ = theta.new_zeros(theta.shape[0], p, p + theta.shape[2])
        return PQ[..., :p], PQ[..., p:]

    def _interval(self, dt: float, unrolled: bool):
        """``P``, ``Q`` go from the previous sample to the new one; then the law moves ``theta``.

        The settings (gain, ``ell``, bounds) are read now; ``unrolled=True``:
        see :func:`law_step`.
        """
        group = self.param_groups[0]
        key = (group["ell"], dt)
        if self._coefficients[0] != key:  # the same dt every step: compute once
            self._coefficients = (key, foh_coefficients(*key))
        theta = self.estimate
        return functools.partial(_interval, coefficients=self._coefficients[1], gain=self._gain,
                                 dt=dt, lower=_as(group["lower"], theta),
                                 upper=_as(group["upper"], theta),
                                 unrolled=unrolled, krylov_dim=group.get("krylov_dim"),
                                 least_squares=group.get("least_squares"),
                                 recursive=bool(group.get("recursive"))
                                 and group.get("least_squares") is not None)

    def prediction_function(self, dt, unrolled=False):
        """The estimate one interval on, from the step's own equations.

        With the Krylov step it skips the filters (the step never forms them)
        and works in a space of at most :data:`PREDICTOR_KRYLOV_DIM`.
        """
        f = self._interval(float(dt), unrolled)
        return functools.partial(f.func, *f.args, **{**f.keywords, "predict": True})

    def predictor_corrector(self, dt, unrolled=False):
        """The predictor and the corrector of the online loop, the corrector reusing the
        predictor's Krylov space.

        With the Krylov step the corrector changes the predictor's interval by
        its new sample alone, so it widens the predictor's space by that
        sample (:func:`krylov_correction`): :data:`CORRECTOR_DEPTH` products
        with ``P`` where a space of its own took ``krylov_dim + 1``. Dense,
        the two are :meth:`prediction_function` and :meth:`interval_function`.
        """
        f = self._interval(float(dt), unrolled)
        predict = functools.partial(f.func, *f.args, **{**f.keywords, "predict": True,
                                                          "memo": True})

        def correct(state, sample, theta, update=True, prediction=None, **extra):
            return f(state, sample, theta, update, prediction=prediction, **extra)
        return predict, correct

    def restart_state(self, state, runs):
        """``P``, ``Q`` of the runs in ``runs`` back to zero: (5)/(34) start afresh."""
        # a new tensor: a reference to the old state stays valid
        keep = (~runs).to(state["PQ"].dtype)
        new = {**state, "PQ": state["PQ"] * keep[:, None, None], "YY": state["YY"] * keep}
        if "regulariser" in state:  # the recursive step starts those runs afresh, R = I
            R = state["inverse"]
            new["regulariser"] = state["regulariser"] * keep[:, None]
            new["inverse"] = torch.where(runs[:, None, None], _identities(*R.shape[:2], R), R)
        return new

    def excitation_matrix(self, state):
        """``P`` (Remark 3, Lemma 3)."""
        return state["PQ"][..., :self.estimate.shape[1]]

    def estimation_error(self) -> torch.Tensor:
        """``M = P theta_hat - Q`` (eqs. (6), (36)), same shape as the estimate."""
        return self._estimation_error(*self.filtered_matrices()).view_as(self.estimate)

    def _estimation_error(self, P, Q):
        return P @ _matrix(self.estimate) - Q

    def error_bound(self) -> torch.Tensor:
        """``||M||_F / lambda_min(P)`` per run, shape ``(B,)``; ``inf`` before excitation.

        With ``M = -P (theta - theta_hat)`` (eq. (12)) this bounds
        ``||theta - theta_hat||_F`` from measured quantities alone when the
        approximation error is zero: the online convergence check of Remark 3.
        """
        M = self.estimation_error().flatten(1).norm(dim=1)
        lam = self.excitation()
        return torch.where(lam > 0, M / lam.clamp(min=torch.finfo(lam.dtype).tiny),
                           torch.full_like(lam, math.inf))

    def error_bound_below(self, tol: float) -> torch.Tensor:
        """``error_bound() < tol`` per run, shape ``(B,)`` of bool, without eigenvalues.

        ``||M||_F / lambda_min(P) < tol`` holds exactly when
        ``P - (||M||_F / tol) I`` is positive definite, which one batched
        Cholesky factorisation decides; the online loop's critic gate calls
        this every step.
        """
        P, Q = self.filtered_matrices()
        return self.error_bound_below_of(tol, P, Q, self.estimate)

    def error_bound_below_of(self, tol: float, P, Q, theta, unrolled: bool = False):
        """:meth:`error_bound_below` of given ``P``, ``Q`` and estimate (a pure function).

        ``unrolled=True`` decides with :func:`positive_definite_unrolled`
        instead of a Cholesky factorisation (for a compiled loop).
        """
        M = (small.matmul(P, _matrix(theta)) - Q).flatten(1).norm(dim=1)
        eye = torch.eye(P.shape[-1], dtype=P.dtype, device=P.device)
        shifted = P - (M / tol)[:, None, None] * eye
        if unrolled:
            return positive_definite_unrolled(shifted)
        return torch.linalg.cholesky_ex(shifted)[1] == 0

    def prediction_residual(self) -> torch.Tensor:
        """The estimate's relative residual on the law's data, ``(B,)``; ``inf`` before any
        (and after loading a state saved without the targets' energy ``YY``).

        ``sqrt(E / YY)`` with ``E = tr(theta^T P theta) - 2 tr(theta^T Q) + YY =
        int e^(-ell (t - s)) |y - theta^T phi|^2 ds``: the share of the filtered
        targets the estimate leaves unexplained, in the same quadrature as
        ``P`` and ``Q``. Unlike :meth:`error_bound` it does not divide by
        ``lambda_min(P)``, and unlike ``M`` it does not vanish when the law has
        merely converged: it is the prediction error of a model on the data it
        was fitted to, a truth-free test of a generic basis's model (the policy
        improvement's ``gate_on='residual'``).
        """
        P, Q = self.filtered_matrices()
        YY = self._state().get("YY")
        if YY is None:
            return torch.full(P.shape[:1], math.inf, dtype=P.dtype, device=P.device)
        return prediction_residual_of(P, Q, YY, self.estimate)

    def load_state_dict(self, state_dict):
        super().load_state_dict(state_dict)
        state = self._state()
        if "sample" in state and "YY" not in state:  # a state saved before YY was kept:
            # unknown, so the residual reads inf (a residual gate stays shut), never too low
            state["YY"] = torch.full(state["sample"].shape[:1], math.nan,
                                     dtype=state["sample"].dtype, device=state["sample"].device)
        # the gain lives in param_groups; rebuild its checked form from what was loaded
        self._gain = self._checked_gain(self.param_groups[0]["gain"], self.estimate)
        # the step the state was saved with (a state saved before the recursive step: dense)
        self.param_groups[0].setdefault("recursive", False)
        self._set_state_keys()
        if "regulariser" in state:  # a fresh run's R is I (a state saved before held 0)
            R, fresh = state["inverse"], state["regulariser"].amax(-1) <= 0
            state["inverse"] = torch.where(fresh[:, None, None], _identities(*R.shape[:2], R), R)


def _identities(B, p, like):
    """``(B, p, p)`` identities like ``like``: a fresh run's ``R`` of the recursive step."""
    return torch.eye(p, dtype=like.dtype, device=like.device).expand(B, p, p).clone()


#: with recursive='auto', least-squares estimates with more rows than this take the
#: recursive step (:func:`recursive_least_squares_step`). Compiled it is a few fused passes
#: over ``R``; eagerly its 60-odd small operations cost about 300-400 us a sample at any
#: size here (the dense step: 70 us at 32 rows, 192 at 108, 330 at 128, 574 at 200), so an
#: eager run gains from 200 rows on, a compiled one well before (the generic-scaling table's
#: 108-feature row, 40 s compiled: 1,740 samples a second against 1,590 dense)
RECURSIVE_ABOVE = 32
#: the recursive step's state: ``R = (P + D)^-1``, the least-squares estimate ``Z``, ``D``'s
#: diagonal, its anchor and the coordinate it tops up next
RECURSIVE_STATE = ("inverse", "ls_estimate", "regulariser", "anchor", "turn")

#: with krylov_dim='auto', estimates with more rows than this take the Krylov step
#: (measured on this project's CPU, one run: the dense step was faster at 136 rows,
#: 660 against 520 samples a second, the Krylov step at 210, 480 against 380)
KRYLOV_ABOVE = 160
#: and its Krylov space has this size (at 528 rows, 10 and 16 both agreed with the
#: dense law to 4e-10 over 1.5 s of learning, after a predictor of 8; the online loop's
#: critic now takes its predictor and corrector below)
KRYLOV_DIM = 10
#: the Krylov space of the critic's predictor (at most); the corrector widens it by
#: :data:`CORRECTOR_DEPTH` products of the new sample's vectors (:func:`krylov_correction`).
#: On the 32-state critic of ``experiments.scaling`` over 1.5 s of learning from t = 0, the
#: final ``W_hat`` against the dense law's: 9.0e-10 (10 and 2: 13 products with ``P`` a
#: sample), 2.2e-9 (8 and 3), 1.0e-8 (8 and 2), 5.5e-9 (10 and 1), 7.5e-10 (14 and 1), 1.4e-5
#: (6 and 3); a corrector with a space of its own of 10 after a predictor of 8: 3.9e-10
#: (20 products). Over 2 s: 3.6e-9 (10 and 2) against 1.4e-7 (its own space)
PREDICTOR_KRYLOV_DIM = 10
CORRECTOR_DEPTH = 2


def _interval(state, sample, theta, update=True, extra=None, *, coefficients, gain, dt, lower,
              upper, unrolled, krylov_dim=None, predict=False, memo=False, prediction=None,
              least_squares=None, recursive=False):
    """See :meth:`ParameterEstimationError.interval_function`; ``predict``: the estimate alone
    (:meth:`ParameterEstimationError.prediction_function`); ``extra``: samples held over the
    interval (off the trajectory, :func:`_rank_two`). With the Krylov step, ``memo``: the
    prediction also returns what its step leaves (or None), and ``prediction``: that, from a
    prediction at another ``sample`` and ``extra`` on the same interval
    (:meth:`ParameterEstimationError.predictor_corrector`)."""
    decay, c0, c1 = coefficients
    start, sample_before = state["PQ"], state["sample"]
    p = start.shape[1]
    krylov = krylov_dim is not None and krylov_dim < p and not unrolled
    # the Krylov step never forms the interval's P, Q: a prediction needs no filter step
    PQ = (None if predict and krylov
          else regressor_filter_step(start, sample_before, sample, decay, c0, c1, unrolled,
                                     extra))
    kept = {k: v for k, v in state.items() if k not in ("PQ", "sample")}  # scale, draws
    if "YY" in state and not predict:  # (a prediction hands on no state)
        kept["YY"] = _target_energy(state["YY"], sample_before, sample, decay, c0, c1, p, extra)
    if recursive:  # the least-squares estimate follows P, Q whether theta moves or not
        U = _rank_two(sample_before, sample, c0, c1, p, extra)[0]
        targets = torch.stack([sample_before[:, p:], sample[:, p:]], 1)
        if extra is not None:
            targets = torch.cat([targets, extra[..., p:]], 1)
        R, Z, D, anchor, turn = recursive_least_squares_step(
            state["inverse"], state["ls_estimate"], state["regulariser"], state["anchor"],
            state["turn"], _matrix(theta), U, _sample_weights(c0, c1, extra), targets,
            PQ[..., :p].diagonal(dim1=-2, dim2=-1).sum(-1), least_squares, decay, unrolled)
        kept.update(inverse=R, ls_estimate=Z, regulariser=D, anchor=anchor, turn=turn)
    space = None  # what a Krylov prediction leaves its corrector
    if not isinstance(update, torch.Tensor) and not update:
        return (theta, space) if predict and memo else theta if predict else (
            {**kept, "PQ": PQ, "sample": sample}, theta)
    # P, Q at the middle of the interval (their trapezoidal mean): the law's step is then
    # second order in dt for P, Q that change over it (the end values would give first)
    if krylov:
        if predict:
            krylov_dim = min(krylov_dim, PREDICTOR_KRYLOV_DIM)
        # the mean, (1 + decay)/2 P_start + U V / 2, applied without forming it: one
        # pass over P per product, where forming it would be two more
        U, V = _rank_two(sample_before, sample, c0, c1, p, extra)
        P0, h = start[..., :p], 0.5 * (1 + decay)

        def mean_P_times(X):
            return torch.baddbmm(small.symmetric_product(P0, X), U, torch.bmm(V[..., :p], X),
                                 beta=h, alpha=0.5)
        if prediction is not None:  # the predictor's U, V changed in the new sample's columns
            U0, V0 = prediction["U"][..., 1:], prediction["V"][:, 1:]
            U1, V1 = U[..., 1:], V[:, 1:]

            def P_change(X):
                return 0.5 * (torch.bmm(U1, torch.bmm(V1[..., :p], X))
                              - torch.bmm(U0, torch.bmm(V0[..., :p], X)))
            Q_change = 0.5 * (torch.bmm(U1, V1[..., p:]) - torch.bmm(U0, V0[..., p:]))
            new = _krylov_law_correction(_matrix(theta), gain, dt, prediction,
                                         mean_P_times, P_change, Q_change,
                                         torch.cat([U1, U0], -1))
        else:
            Q_mid = torch.baddbmm(start[..., p:], U, V[..., p:], beta=h, alpha=0.5)
            keep = predict and memo
            new = _krylov_law_step(_matrix(theta), Q_mid, gain, dt, krylov_dim, mean_P_times,
                                   memo=keep)
            if keep:
                new, space = new[0], {**new[1], "U": U, "V": V}
    elif recursive:  # theta' = -gain (theta - Z), exactly over the interval with Z held
        th = _matrix(theta)
        rate = -(math.expm1(-gain * dt) if isinstance(gain, float) else torch.expm1(-gain * dt))
        new = th + (Z - th) * rate
    elif least_squares is not None:
        mid = (start + PQ) * 0.5
        new = least_squares_step(_matrix(theta), mid[..., :p], mid[..., p:], gain, dt,
                                 least_squares, unrolled)
    else:
        mid = (start + PQ) * 0.5
        new = law_step(_matrix(theta), mid[..., :p], mid[..., p:], gain, dt, unrolled,
                       krylov_dim)
    new = new.view_as(theta)
    if lower is not None or upper is not None:
        new = new.clamp(min=lower, max=upper)
    new = where_update(update, new, theta)
    if predict:
        return (new, space) if memo else new
    return {**kept, "PQ": PQ, "sample": sample}, new


def prediction_residual_of(P, Q, YY, theta):
    """:meth:`ParameterEstimationError.prediction_residual` of given ``P``, ``Q``, ``YY``."""
    theta = _matrix(theta)
    E = (theta * (P @ theta - 2 * Q)).flatten(1).sum(1) + YY
    return torch.where(YY > 0, (E.clamp(min=0) / YY.clamp(min=torch.finfo(YY.dtype).tiny)).sqrt(),
                       torch.full_like(YY, math.inf))


def _target_energy(YY, sample0, sample1, decay, c0, c1, p, extra=None):
    """``YY`` over one interval, the same products as :func:`_rank_two` in its target rows."""
    new = YY * decay + c0 * sample0[:, p:].square().sum(1) + c1 * sample1[:, p:].square().sum(1)
    if extra is not None:
        new = new + (c0 + c1) * extra[..., p:].square().sum(-1).mean(-1)
    return new


def _as(bound, like):
    """A bound as a tensor like the estimate, infinite entries as the largest finite value.

    (The same clamp; a compiled graph's C++ code does not take infinite constants.)
    """
    if bound is None:
        return None
    finfo = torch.finfo(like.dtype)
    return torch.as_tensor(bound, dtype=like.dtype, device=like.device).clamp(finfo.min,
                                                                              finfo.max)

