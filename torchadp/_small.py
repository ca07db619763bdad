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
