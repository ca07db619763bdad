"""``lambda_min`` of a slowly changing sequence of large symmetric PSD matrices, warm-started.

The records of a long run ask for ``lambda_min(P1)`` every few samples, and
``P1`` moves little between two records. ``eigvalsh`` pays a full
tridiagonalisation each time (2.3-3.2 ms at ``p = 264`` here). A block of
approximate lowest eigenvectors carried from the last matrix, one step of
inverse iteration with the last matrix's Cholesky factor, Rayleigh-Ritz on the
new matrix, and one Cholesky that certifies the result cost 0.65-1.0 ms there.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

#: the approximate lowest eigenvectors carried from one matrix to the next: the
#: inverse iteration converges at about ``(lambda_1 / lambda_{BLOCK+1})^2`` a step
BLOCK = 8
#: the certified relative accuracy of ``lambda_min`` (below, the absolute one wins)
RTOL = 1e-10
#: the absolute accuracy, in ``eps ||P||_F``: about ``eigvalsh``'s own rounding,
#: and the least margin at which a shifted Cholesky tells ``lambda_min`` above
#: from below the shift (on the 264-feature row's 1,000 records none failed by it)
ATOL_EPS = 4.0
#: inverse-iteration steps before ``eigh`` is asked (the first with the last
#: matrix's factor, the others with this matrix's own)
ITERATIONS = 3


class WarmStart(NamedTuple):
    """What one call of :func:`smallest_eigenvalue` hands the next.

    ``vectors (..., p, k)``: orthonormal, near the lowest eigenvectors;
    ``factor (..., p, p)``: a Cholesky factor of the last matrix, scaled to
    ``||P||_F = 1`` and shifted by less than its ``lambda_min`` (the inverse
    iteration's operator).
    """

    vectors: torch.Tensor
    factor: torch.Tensor


def _shifted_factor(A, shift):
    """Cholesky of ``A - shift I`` (``shift`` a number or ``(...)``) and its ``info``: 0 iff
    ``shift < lambda_min`` (Sylvester's inertia: the factor exists iff the shifted matrix is
    PD), up to rounding."""
    shifted = A.clone()
    shifted.diagonal(dim1=-2, dim2=-1).sub_(torch.as_tensor(shift, dtype=A.dtype)[..., None])
    return torch.linalg.cholesky_ex(shifted)


def _operator(A, atol):
    """The Cholesky factor of ``A + atol I``, the identity where ``A`` is not PSD beyond
    rounding: any subspace the iteration is given still bounds ``lambda_min`` from above."""
    factor, info = _shifted_factor(A, -atol)
    return torch.where((info == 0)[..., None, None], factor, torch.eye(
        A.shape[-1], dtype=A.dtype, device=A.device))


def smallest_eigenvalue(P: torch.Tensor, start: WarmStart | None = None, *, block: int = BLOCK,
                        rtol: float = RTOL, iterations: int = ITERATIONS):
    """``(lambda_min, next_start)`` of symmetric PSD ``P (..., p, p)``, clamped at 0.

    Without ``start``, by ``eigh``, which gives the first start. With it (the
    previous call's, on a nearby matrix): ``Q = orth(factor^{-1} vectors)``,
    the Ritz values of ``Q^T P Q``, and the least of them, ``theta``, taken
    where the Cholesky of ``P - (theta - tol) I`` exists, ``tol =
    max(rtol theta, ATOL_EPS eps ||P||_F)``. A Ritz value is at least
    ``lambda_min``, and the factor exists only if ``lambda_min > theta - tol``:
    the value is within ``tol`` of ``lambda_min``, even where a new direction
    became the lowest. Matrices not so certified in ``iterations`` steps take
    ``eigh``, which refreshes their start. Each matrix is scaled to ``||P||_F
    = 1`` first (a zero matrix gives 0); one with a non-finite entry gives NaN.
    """
    if P.ndim < 2 or P.shape[-1] != P.shape[-2]:
        raise ValueError(f"P must be square matrices (..., p, p), got shape {tuple(P.shape)}")
    if block < 1 or iterations < 1 or not rtol >= 0:
        raise ValueError(f"block and iterations must be >= 1 and rtol >= 0, got {block}, "
                         f"{iterations}, {rtol}")
    if start is not None and (start.vectors.shape[:-1] != P.shape[:-1]
                              or start.factor.shape != P.shape):
        raise ValueError(f"start is for matrices of shape {tuple(start.factor.shape)}, P has "
                         f"{tuple(P.shape)}")
    norm = torch.linalg.matrix_norm(P)
    finite = torch.isfinite(norm)
    scale = torch.where(finite & (norm > 0), norm, torch.ones_like(norm))
    A = torch.where(finite[..., None, None], P / scale[..., None, None], torch.zeros_like(P))
    atol = ATOL_EPS * torch.finfo(P.dtype).eps  # of ||A||_F = 1
    if start is None:
        values, vectors = torch.linalg.eigh(A)
        lam, start = values[..., 0], WarmStart(vectors[..., :block], _operator(A, atol))
    else:
        lam, start = _warm(A, start, rtol, atol, iterations)
    return torch.where(finite, lam.clamp(min=0) * scale, torch.nan), start


def _warm(A, start, rtol, atol, iterations):
    """:func:`smallest_eigenvalue` from ``start``, of matrices ``A`` of unit norm."""
    vectors, factor = start
    lam = torch.full(A.shape[:-2], torch.nan, dtype=A.dtype, device=A.device)
    done = torch.zeros_like(lam, dtype=torch.bool)
    next_factor, operator = factor, factor
    for step in range(iterations):
        Q = torch.linalg.qr(torch.cholesky_solve(vectors, operator)).Q
        theta, S = torch.linalg.eigh(Q.mT @ (A @ Q))
        vectors = Q @ S
        low = theta[..., 0]
        certificate, info = _shifted_factor(A, low - torch.clamp(rtol * low.abs(), min=atol))
        new = (info == 0) & ~done
        lam = torch.where(new, low, lam)
        next_factor = torch.where(new[..., None, None], certificate, next_factor)
        done = done | new
        if bool(done.all()):
            return lam, WarmStart(vectors, next_factor)
        if step == 0:  # the last matrix's factor did not do: this one's own, shifted to 0
            operator = _operator(A, atol)
    missing = ~done
    values, fresh = torch.linalg.eigh(A[missing])
    return lam.index_put((missing,), values[..., 0]), WarmStart(
        vectors.index_put((missing,), fresh[..., :vectors.shape[-1]]),
        next_factor.index_put((missing,), operator[missing]))


def smallest_eigenvalues(P: torch.Tensor, start: WarmStart | None = None, **options):
    """:func:`smallest_eigenvalue` along a sequence ``P (R, ..., p, p)``, each matrix
    warm-started from the one before: ``(lambda_min (R, ...), the next start)``."""
    values = []
    for matrices in P:
        value, start = smallest_eigenvalue(matrices, start, **options)
        values.append(value)
    return torch.stack(values), start
