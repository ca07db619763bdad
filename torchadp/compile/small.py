"""Products of the small matrices of one sample, in the form each execution mode runs best.

Eagerly, one library call (``F.linear``, ``@``) is the cheapest; inside a
compiled graph a library call is an opaque kernel per sample, while the same
product written as a broadcast multiply-and-sum fuses with the elementwise work
around it (at 256 runs the compiled chunk spent most of a sample in such calls).
"""

from __future__ import annotations

import torch
from torch.nn import functional as F

#: whether a graph is being built (dynamo or export): the library calls then give way
compiling = torch.compiler.is_compiling


def linear(x: torch.Tensor, M: torch.Tensor) -> torch.Tensor:
    """``x M^T`` for ``x (..., k)`` and ``M (j, k)``: ``(..., j)``."""
    if compiling():
        return (x.unsqueeze(-2) * M).sum(-1)
    return F.linear(x, M)  # no transposed view (a compiled graph's inputs may not alias)


def matmul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``a @ b`` for batched small matrices ``a (..., i, k)``, ``b (..., k, j)``."""
    if compiling():
        return (a.unsqueeze(-1) * b.unsqueeze(-3)).sum(-2)
    return a @ b


def outer_sum(U: torch.Tensor, V: torch.Tensor) -> torch.Tensor:
    """``U @ V`` for ``U (B, p, g)``, ``V (B, g, q)`` of a few terms, as their ``g`` outer
    products added up elementwise (in a graph: a sum over ``g`` there is a reduction,
    which a join copies, where these terms fuse with what reads them)."""
    terms = [U[..., j, None] * V[..., j, None, :] for j in range(U.shape[-1])]
    total = terms[0]
    for term in terms[1:]:
        total = total + term
    return total


#: up to this many columns a large matrix is multiplied column by column (below)
THIN_COLUMNS = 8


def symmetric_product(P: torch.Tensor, X: torch.Tensor) -> torch.Tensor:
    """``P @ X`` for a large symmetric ``P (B, p, p)`` and ``X (B, p, c)`` of a few columns.

    Computed as ``(X^T P)^T``, which a symmetric ``P`` makes the same: a
    compiled graph's reduction then runs down ``P``'s columns with its rows
    in SIMD (at ``p = 528`` here, 59 us a column against 115 us for ``P X``
    reduced along the rows), and eagerly MKL's product takes 64 us against 78.
    A product costs a pass over ``P``'s memory. With 2 to
    :data:`THIN_COLUMNS` columns the columns go one by one: MKL's matrix
    product packs ``P`` first (two columns: 173 us), and a compiled graph's
    reduction over two columns at once took longer than two of one column.
    """
    if X.shape[-1] == 1 or X.shape[-1] > THIN_COLUMNS:
        return (X.mT @ P).mT
    return torch.cat([(x.mT @ P).mT for x in X.split(1, -1)], -1)


def solve_unrolled(D, r):
    """``D^-1 r`` by Gaussian elimination written out row by row, ``D (B, p, p)``, ``r (B, p, q)``.

    No pivoting: for the symmetric positive definite ``D`` of :func:`law_step`
    none is needed. Made of elementwise operations only, so a compiled loop
    fuses it (a ``torch.linalg`` call there is a library call per step); the
    number of operations grows as ``p^2``, so it is for small ``p``. ``D`` and
    ``r`` broadcast over the runs, as ``torch.linalg.solve``'s arguments do.
    """
    # (not torch.broadcast_shapes: its first call imports sympy, 0.6 s of a process)
    p, B = D.shape[-1], max(D.shape[0], r.shape[0])
    rows = list(torch.cat([D.expand(B, -1, -1), r.expand(B, -1, -1)], dim=-1).unbind(-2))
    for i in range(p):
        rows[i] = rows[i] / rows[i][:, i:i + 1]
        for j in range(p):
            if j != i:
                rows[j] = rows[j] - rows[j][:, i:i + 1] * rows[i]
    return torch.stack(rows, dim=-2)[..., p:]


def psd_factor_unrolled(X: torch.Tensor) -> torch.Tensor:
    """Lower ``L`` with ``L L^T = X`` for a small symmetric positive semi-definite ``X (B, k, k)``.

    Cholesky written out elementwise, a column with a zero pivot set to zero (a
    singular ``X``, where ``torch.linalg.cholesky`` fails). ``k^3 / 6`` operations.
    """
    k = X.shape[-1]
    tiny = torch.finfo(X.dtype).tiny
    L = [[None] * k for _ in range(k)]
    for j in range(k):
        d = X[:, j, j] - sum((L[j][a] * L[j][a] for a in range(j)), torch.zeros_like(X[:, 0, 0]))
        pivot = d.clamp(min=0).sqrt()
        inv = torch.where(pivot > 0, 1 / pivot.clamp(min=tiny), torch.zeros_like(pivot))
        L[j][j] = pivot
        for i in range(j + 1, k):
            L[i][j] = (X[:, i, j] - sum((L[i][a] * L[j][a] for a in range(j)),
                                        torch.zeros_like(pivot))) * inv
    zero = torch.zeros_like(X[:, 0, 0])
    return torch.stack([torch.stack([L[i][j] if j <= i else zero for j in range(k)], -1)
                        for i in range(k)], -2)


def solve_normal(g: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """``g^+ v = (g^T g)^-1 g^T v``, ``(B, m)``, for ``g (B, n, m)`` of full column rank.

    Compiled, the normal equations are solved by :func:`solve_unrolled` (``g^T g``
    is positive definite): elementwise, so the graph fuses it.
    """
    gt = g.mT
    if compiling():
        return solve_unrolled(matmul(gt, g), matmul(gt, v.unsqueeze(-1))).squeeze(-1)
    return torch.linalg.solve(gt @ g, gt @ v.unsqueeze(-1)).squeeze(-1)
