"""The private torch names the model, the laws and the runtime use, each wrapped once here.

Everything else of torchadp reaches torch's internals through this module or
its neighbours in :mod:`torchadp.compile`; the table in that package's
docstring lists each use with its supported alternative.
"""

from __future__ import annotations

import torch


def copy_all_(targets: list, sources: list) -> None:
    """``t.copy_(s)`` for each pair, in one call (``torch._foreach_copy_``).

    The supported form is a loop of :meth:`torch.Tensor.copy_`; an eager
    sample copies 8 tensors twice, and one call in place of 16 saves about
    30 us of its 300 (one run of the paper's plant).
    """
    torch._foreach_copy_(targets, sources)


def scan(combine, init, xs):
    """``torch._higher_order_ops.scan``: ``combine`` applied along ``xs``' first dimension.

    A prototype of torch with no public name yet: a compiled graph holds
    the whole loop (inductor's C++ wrapper makes it a C++ loop), where a
    Python loop would unroll into a graph of every step.
    """
    from torch._higher_order_ops.scan import scan as _scan

    return _scan(combine, init, xs)


def force_stride_order(t: torch.Tensor, strides: list) -> torch.Tensor:
    """``t`` held in a buffer of ``strides`` inside a graph inductor builds.

    ``torch.ops.prims.inductor_force_stride_order``, registered by importing
    ``torch._inductor.inductor_prims``: inductor's own layout constraint, with
    no public counterpart (``torch.Tensor.contiguous`` is a no-op in a graph
    whose value is already contiguous as a view).
    """
    import torch._inductor.inductor_prims  # noqa: F401  (registers the op)

    return torch.ops.prims.inductor_force_stride_order(t, strides)
