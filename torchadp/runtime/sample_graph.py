"""The sampled controller's sample as one function of its buffers, and that function compiled.

The buffers (:class:`~torchadp.SampledController`): the packed state
``(width, B)``; the inputs ``(B, n + 1)``, the measurement and the row of the
reference's table; the table ``(lookahead, rows, B)``
(:class:`~torchadp.runtime.reference.ReferenceBlocks`). The sample writes one
``(width + m + flags, B)`` tensor: the new state, the control and the flags
(a bad measurement, a bad step, the gate's mask).
"""

from __future__ import annotations

import torch

from .step import AOT_OPTIONS, INDUCTOR_OPTIONS, LARGE, out_of_bounds


def sample_function(step, packing, rows, bounds, gated: bool, n: int):
    """``sample(state, inputs, table) -> (width + m + flags, B)`` through ``step.sample``.

    ``bounds``: ``(measurement, [u, C_hat, W_hat])`` entry bounds, or None: a
    run whose measurement or step is out of them keeps its state.
    """
    def sample(flat, inputs, table):
        y = inputs[:, :n]
        row = table.index_select(0, inputs[:1, n].long())
        parts = {k: v[0] for k, v in rows.unpack(row).items()}
        ref = tuple(parts[f"ref.{k}"] for k in range(3))
        feedforward = tuple(parts[f"feedforward.{k}"] for k in range(3))
        state = packing.unpack(flat)
        new, out = step.sample(state, y, ref, feedforward, parts.get("probe"))
        flags = []
        if bounds is not None:
            bad_y = out_of_bounds((y,), bounds[0])
            bad_step = out_of_bounds((new["u"], new["C_hat"], new["W_hat"]), bounds[1])
            keep = bad_y | bad_step
            new = {k: torch.where(keep.view(-1, *([1] * (v.ndim - 1))), state[k], v)
                   for k, v in new.items()}
            flags = [bad_y, bad_step]
        if gated:
            flags.append(out["learning"])
        rest = [new["u"].T] + [f.to(flat.dtype)[None] for f in flags]
        return torch.cat(packing.pieces(new, flat.dtype) + rest, dim=0)

    return sample


def compiled_run(function, args: tuple, buffer: torch.Tensor, large: bool = False):
    """``(run, package)``: ``run()`` writes ``function(*args)``, compiled, into ``buffer``.

    ``large``: a sample of large laws (their solves torch.linalg's), its
    package built in SIMD C++ (:data:`~torchadp.runtime.step.LARGE`). Not
    ``torch.compile``'s graph: with the C++ wrapper its precompiled header is
    shared with the scalar builds of the process, and a SIMD build after one
    failed to compile (``at::vec`` undeclared, torch 2.13).

    On CPU a package (:mod:`torchadp.aot`) bound to the buffers
    (:class:`~torchadp.aot.Bound`: no torch call from Python), ``package`` its
    path; elsewhere, or with packages off, ``torch.compile``'s graph (``package`` None).
    """
    from ..compile import packages as aot

    if buffer.device.type == "cpu":
        sample = tuple(a.clone() for a in args)
        options = {**AOT_OPTIONS, **LARGE} if large else AOT_OPTIONS
        built = aot.packaged(function, function, sample, sample, options, key={"sampled": 1})
        if built is not None:
            run, path = built
            if isinstance(run, aot._CModel):
                try:
                    return aot.Bound(run, list(args), [buffer]).run, path
                except (OSError, AttributeError):  # no libtorch_cpu.so's C shim by that name
                    pass
            return (lambda: buffer.copy_(run(*args)[0])), path
    options = INDUCTOR_OPTIONS if buffer.device.type == "cpu" else {}
    compiled = torch.compile(function, fullgraph=True, dynamic=False,
                             options={k: v for k, v in options.items()
                                      if k != "unsafe_marked_cacheable_functions"})

    def run():
        with torch.no_grad():
            buffer.copy_(compiled(*args))

    return run, None
