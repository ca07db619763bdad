"""The policy improvement's packaged rollouts, as tensors and written out, scalar and SIMD.

    python -m benchmarks.rollout_simd
    python -m benchmarks.rollout_simd --rollouts 128 2048 8192

For each count of rollouts (one tile: one call of a package), the paper's
objective with its gradient (``torchadp.improvement.sensitivity``, the
experiment's defaults, starts of its first improvement repeated over runs of
128 starts) is built into four packages in a fresh cache directory: its rollouts
as tensors and written out number by number, each in scalar C++ and with SIMD;
each is timed over repeated calls (best of five). Prints each build's seconds, a
call's milliseconds and the nanoseconds a rollout, and how far each package's
figures are from the eager graph's of its layout. ``Packaged.SIMD_ROLLOUTS``
decides which build an evaluation gets, ``TILE_ROLLOUTS`` the tiles' size. A
figure, not a test: the numbers depend on the machine and its load. (Each
build finds its SIMD afresh, ``torchadp.compile.inductor.fresh_vec_isa``: before
2026-12-21 a process's later builds could take another width than its first.)
"""

from __future__ import annotations

import argparse
import tempfile
import time

import torch

from experiments import na2014
from torchadp import aot
from torchadp.improvement import sensitivity

STARTS = 128


def _tables(loop, runs: int):
    """``(W, C_hat, e0, xd, us)`` of ``runs`` runs of ``STARTS`` starts each."""
    controller, improvement = loop.controller, loop.improvement
    W = controller.critic.W_hat.detach() * (1 + 0.1 * torch.linspace(0, 1, runs))[:, None]
    C_hat = controller.identifier.C_hat.detach().expand(runs, -1, -1).contiguous()
    _, e0, xd, us = improvement._stage_tables(controller, 0.0, loop.reference,
                                              torch.full((1,), 0.5), torch.arange(1))
    return (W, C_hat, e0[:STARTS].repeat(runs, 1),
            xd[:, :, :STARTS].repeat(1, 1, runs, 1).contiguous(),
            us[:, :, :STARTS].repeat(1, 1, runs, 1).contiguous())


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.rollout_simd",
                                description=__doc__.split("\n")[0])
    p.add_argument("--rollouts", type=int, nargs="+", default=[128, 8192],
                   help=f"rollouts a tile (multiples of {STARTS})")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    torch.set_default_dtype(torch.float64)
    loop = na2014.build({**na2014.DEFAULTS, "scenario": "noise-free", "noise": 0.0},
                        compile=False)
    improvement = loop.improvement
    steps = max(1, round(improvement.horizon / improvement.dt))
    dt = improvement.horizon / steps
    print("rollouts  layout       build    build s  call ms  ns a rollout  |package - eager|")
    for count, written_out, simd in ((c, w, s) for c in args.rollouts for w in (False, True)
                                     for s in (False, True)):
        if count % STARTS:
            p.error(f"--rollouts must be multiples of {STARTS}, got {count}")
        eager, graph = (sensitivity.cost_and_gradient(loop.controller, dt, improvement.decay,
                                                      graph=g, per_rollout=True,
                                                      written_out=written_out)
                        for g in (False, True))
        inputs = _tables(loop, count // STARTS)
        exact = eager(*inputs)
        with tempfile.TemporaryDirectory() as cache:
            aot.set_cache_dir(cache)
            started = time.perf_counter()
            run, _ = aot.packaged(graph, eager, inputs, (*inputs[:3], inputs[3][:1],
                                                         inputs[4][:1]),
                                  {"cpp.vec_isa_ok": simd})
            build = time.perf_counter() - started
            error = max(float((a.double() - b.double()).abs().max())
                        for a, b in zip(run(*inputs), exact))
            repeat, best = max(3, 2000 // (count // STARTS)), float("inf")
            for _ in range(5):
                started = time.perf_counter()
                for _ in range(repeat):
                    run(*inputs)
                best = min(best, (time.perf_counter() - started) / repeat)
        print(f"{count:8d}  {'written out' if written_out else 'tensors':11s}  "
              f"{'SIMD' if simd else 'scalar':6s} {build:8.1f} {best * 1e3:8.3f} "
              f"{best / count * 1e9:13.0f}  {error:.1e}")
    aot.set_cache_dir(None)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
