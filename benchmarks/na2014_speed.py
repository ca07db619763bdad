"""Wall time of the paper's noise-free 20 s run (dt = 1e-3, float64, CPU).

    python -m benchmarks.na2014_speed            # B = 1 and B = 1024, eager
    python -m benchmarks.na2014_speed --compile  # also with torch.compile
    python -m benchmarks.na2014_speed --compile --no-checks --batches 1

Prints seconds per run and microseconds per step; with ``--compile``, also
the first step (where the compile happens; each new loop recompiles, from the
disk cache after the first time) and the steady per-step cost after it. A
figure, not a test: the numbers depend on the machine.
"""

from __future__ import annotations

import argparse
import time

import torch

from experiments import na2014


def time_run(batch, compile, T=20.0, checks=True):
    """The experiment's noise-free loop (its defaults, float64, CPU), run and timed."""
    settings = dict(na2014.DEFAULTS, scenario="noise-free", noise=0.0, batch=batch, T=T)
    off = {} if checks else dict(guard=None, excitation_watch=None)
    loop = na2014.build(settings, compile=compile, **off)
    start = time.perf_counter()
    tr = loop.run()
    return time.perf_counter() - start, tr.steps, tr.extra.get("first_step_s", 0.0)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--compile", action="store_true", help="also time torch.compile")
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 1024])
    parser.add_argument("--T", type=float, default=20.0)
    parser.add_argument("--no-checks", action="store_true",
                        help="without the fault guard and the excitation watch")
    args = parser.parse_args(argv)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, float64, CPU, "
          f"noise-free, T = {args.T} s, dt = 1e-3"
          + (", no fault guard or excitation watch" if args.no_checks else ""))
    modes = [False, True] if args.compile else [False]
    for compile in modes:
        for batch in args.batches:
            if compile:  # fill the compile cache first
                time_run(batch, True, T=0.01, checks=not args.no_checks)
            wall, steps, first = time_run(batch, compile, T=args.T, checks=not args.no_checks)
            label = "compiled" if compile else "eager"
            line = f"{label:8s} B = {batch:5d}: {wall:7.2f} s  ({wall / steps * 1e6:7.1f} us/step)"
            if compile:
                line += (f"; first step {first:.2f} s, then "
                         f"{(wall - first) / (steps - 1) * 1e6:.1f} us/step")
            print(line)


if __name__ == "__main__":
    main()
