"""Wall time of the paper's noise-free 20 s run: eager, compiled, and an LSODA solve.

    python -m benchmarks.na2014_speed                       # B = 1, 16, 256, 1024
    python -m benchmarks.na2014_speed --batches 1 --T 20

For each batch size, in one process: the eager loop; the compiled loop twice
(the first run builds the chunk's package or loads it from the cache, the
second builds a new loop, which loads it again; :mod:`torchadp.aot`); and,
for B = 1, the reference a user would write without torchadp:
``benchmarks/lsoda_na2014.py``, the same continuous-time equations in
numpy, solved by scipy's LSODA (its whole process: ``benchmarks.process_wall``).
The library's runs use the experiment's defaults with the paper's critic law (``--critic
law``: critic gate 0.05, fault guard and excitation watch on; what the policy improvement
adds is ``python -m benchmarks.improvement_cost``); "gate off" repeats the compiled run with
the critic learning from t = 0, the LSODA problem's setting. Prints seconds, microseconds
per step and ratios. Run it twice: the second process shows what a warm cache costs. A
figure, not a test: the numbers depend on the machine and its load.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from benchmarks import lsoda_na2014
from experiments import na2014


def time_run(batch, T, compile, **changes):
    """Build and run the experiment's noise-free loop.

    Returns ``(wall_s, first_s, steady_s, threads)``: the whole run, its first
    chunk (where a compile happens), the rest's cost scaled to the whole run,
    and the threads the compiled chunks ran the batch in.
    """
    settings = {**na2014.DEFAULTS, "scenario": "noise-free", "noise": 0.0, "batch": batch,
                "T": T, "critic": "law", **changes}
    loop = na2014.build(settings, compile=compile)
    start = time.perf_counter()
    tr = loop.run()
    wall = time.perf_counter() - start
    first = tr.extra["first_step_s"]
    done = loop._chunk_steps or 1
    return (wall, first, (wall - first) * tr.steps / (tr.steps - done),
            tr.extra.get("chunk_threads", 1))


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 16, 256, 1024])
    parser.add_argument("--T", type=float, default=20.0)
    parser.add_argument("--no-eager", action="store_true", help="skip the eager runs")
    args = parser.parse_args(argv)
    steps = round(args.T / na2014.DEFAULTS["dt"])
    print(f"torch {torch.__version__}, float64, CPU, noise-free, T = {args.T} s, "
          f"dt = 1e-3 ({steps} steps); one intra-op thread (eager: below 2048 runs); "
          f"'threads': those the compiled chunks run the batch in (one per core, at most one "
          f"per 512 runs)")
    ref_wall = None
    if 1 in args.batches:
        settings = {k: na2014.DEFAULTS[k] for k in lsoda_na2014.SETTINGS}
        ref_wall, W, C = lsoda_na2014.solve(args.T, **settings)
        print(f"LSODA (scipy, rtol 1e-8), B = 1, critic learning from t = 0: {ref_wall:.2f} s; "
              f"W(T) = {np.round(W, 4).tolist()}")
    print(f"{'B':>5}  {'eager s':>8}  {'compiled, 1st run s':>19}  {'2nd run s':>9}  "
          f"{'without compile s':>17}  {'us/step':>7}  {'eager/compiled':>14}  "
          f"{'LSODA/compiled':>14}  threads")
    for batch in args.batches:
        eager = None if args.no_eager else time_run(batch, args.T, False)[0]
        first = time_run(batch, args.T, True)[0]
        second, _, steady, threads = time_run(batch, args.T, True)
        cols = [f"{batch:>5}", f"{eager:8.2f}" if eager else f"{'-':>8}", f"{first:19.2f}",
                f"{second:9.3f}", f"{steady:17.3f}", f"{steady / steps * 1e6:7.1f}",
                f"{eager / steady:14.1f}" if eager else f"{'-':>14}",
                f"{ref_wall / steady:14.1f}" if ref_wall and batch == 1 else f"{'-':>14}",
                f"{threads:>7}"]
        print("  ".join(cols))
        if batch == 1:
            gate_off = time_run(1, args.T, True, critic_gate=None)[2]
            print(f"      the same with the critic learning from t = 0 (the LSODA problem): "
                  f"{gate_off:.3f} s without compile, LSODA/compiled {ref_wall / gate_off:.1f}")
    print("1st run: build the chunk's package (or load it), then run; 2nd run: a new loop, which "
          "loads it; 'without compile' scales the run after the first chunk to the whole run")


if __name__ == "__main__":
    main()
