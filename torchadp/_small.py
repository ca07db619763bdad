"""Products of the small matrices of one sample, in the form each execution mode runs best.

Eagerly, one library call (``F.linear``, ``@``) is the cheapest; inside a
compiled graph a library call is an opaque kernel per sample, while the same
product written as a broadcast multiply-and-sum fuses with the elementwise work
around it (at 256 runs the compiled chunk spent most of a sample in such calls).
"""

from __future__ import annotations

import torch
from torch.nn import functional as F

_compiling = torch.compiler.is_compiling


def linear(x: torch.Tensor, M: torch.Tensor) -> torch.Tensor:
    """``x M^T`` for ``x (..., k)`` and ``M (j, k)``: ``(..., j)``."""
    if _compiling():
        return (x.unsqueeze(-2) * M).sum(-1)
    return F.linear(x, M)  # no transposed view (a compiled graph's inputs may not alias)


def matmul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``a @ b`` for batched small matrices ``a (..., i, k)``, ``b (..., k, j)``."""
    if _compiling():
        return (a.unsqueeze(-1) * b.unsqueeze(-3)).sum(-2)
    return a @ b


def solve_unrolled(D, r):
    """``D^-1 r`` by Gaussian elimination written out row by row, ``D (B, p, p)``, ``r (B, p, q)``.

    No pivoting: for the symmetric positive definite ``D`` of :func:`law_step`
    none is needed. Made of elementwise operations only, so a compiled loop
    fuses it (a ``torch.linalg`` call there is a library call per step); the
    number of operations grows as ``p^2``, so it is for small ``p``.
    """
    p = D.shape[-1]
    rows = list(torch.cat([D, r], dim=-1).unbind(-2))
    for i in range(p):
        rows[i] = rows[i] / rows[i][:, i:i + 1]
        for j in range(p):
            if j != i:
                rows[j] = rows[j] - rows[j][:, i:i + 1] * rows[i]
    return torch.stack(rows, dim=-2)[..., p:]


def solve_normal(g: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """``g^+ v = (g^T g)^-1 g^T v``, ``(B, m)``, for ``g (B, n, m)`` of full column rank.

    Compiled, the normal equations are solved by :func:`solve_unrolled` (``g^T g``
    is positive definite): elementwise, so the graph fuses it.
    """
    gt = g.mT
    if _compiling():
        return solve_unrolled(matmul(gt, g), matmul(gt, v.unsqueeze(-1))).squeeze(-1)
    return torch.linalg.solve(gt @ g, gt @ v.unsqueeze(-1)).squeeze(-1)


#: sweeps of :func:`eigenvalue_range_unrolled` (Jacobi converges quadratically: the worst of
#: 300,000 3 x 3 matrices, clustered, rank-deficient and scaled ones among them, was within
#: 4e-10 of eigvalsh after 3 sweeps, 2e-15 after 4)
JACOBI_SWEEPS = 5


def eigenvalue_range_unrolled(P: torch.Tensor):
    """``(lambda_min, lambda_max)`` of each symmetric ``P (..., p, p)``, ``p <= 3``, elementwise.

    Cyclic Jacobi rotations (:data:`JACOBI_SWEEPS` sweeps) on the entries as
    tensors of their own: made of elementwise operations only, so a compiled
    graph runs it in its loops over the runs (``eigvalsh`` there is a library
    call). Each rotation is orthogonal, so the eigenvalues come out to about
    ``1e-16 lambda_max``, as ``eigvalsh``'s.
    """
    p = P.shape[-1]
    if p > 3:
        raise ValueError(f"eigenvalue_range_unrolled needs p <= 3, got P of shape "
                         f"{tuple(P.shape)}")
    a = {(i, j): P[..., i, j] for i in range(p) for j in range(i, p)}
    for _ in range(JACOBI_SWEEPS if p == 3 else 1 if p == 2 else 0):
        for i, j in ((0, 1), (0, 2), (1, 2))[:3 if p == 3 else 1]:
            apq = a[i, j]
            zero = apq == 0
            tau = (a[j, j] - a[i, i]) / torch.where(zero, 1, 2 * apq)
            big = tau.abs() > 1  # t = tan of the angle, the smaller root, without overflow
            root = torch.where(big, tau.abs() * (1 + torch.sqrt(1 + (1 / tau) ** 2)),
                               tau.abs() + torch.sqrt(1 + tau * tau))
            t = torch.where(zero, 0, torch.where(tau >= 0, 1, -1) / root)
            c = 1 / torch.sqrt(1 + t * t)
            s = t * c
            a[i, i], a[j, j], a[i, j] = a[i, i] - t * apq, a[j, j] + t * apq, torch.zeros_like(apq)
            for k in range(p):
                if k not in (i, j):
                    ki, kj = (min(k, i), max(k, i)), (min(k, j), max(k, j))
                    a[ki], a[kj] = c * a[ki] - s * a[kj], s * a[ki] + c * a[kj]
    diagonal = torch.stack([a[i, i] for i in range(p)], -1)
    return diagonal.amin(-1), diagonal.amax(-1)
