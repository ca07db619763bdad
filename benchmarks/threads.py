"""Cost per step of the paper's loop on one thread and on two, by batch size.

    python -m benchmarks.threads                          # eager, B = 1 ... 16384
    python -m benchmarks.threads --batches 1 1024
    python -m benchmarks.threads --compiled --batches 64 128 256 1024

Eager: 1 and 2 intra-op threads. ``--compiled``: the compiled loop on one
thread and with its chunks in two tiles of the batch (``threads=1`` against
``threads=2``), on the idle machine and beside a process that keeps a core busy
(the load that made torch's default threads many times slower); the run's
first chunk (its compile or cache load) is left out. Runs each pair twice,
interleaved, so load on a shared machine falls on both alike; prints
microseconds per step and the ratio. A figure, not a test: the numbers depend
on the machine.
"""

from __future__ import annotations

import argparse
import contextlib
import subprocess
import sys
import time

from experiments import na2014


def us_per_step(batch, threads, steps, compiled=False):
    settings = dict(na2014.DEFAULTS, scenario="noise-free", noise=0.0, batch=batch,
                    T=steps * na2014.DEFAULTS["dt"], threads=threads)
    loop = na2014.build(settings, compile=compiled)
    start = time.perf_counter()
    tr = loop.run()
    wall = time.perf_counter() - start
    if not compiled:
        return wall / steps * 1e6
    return (wall - tr.extra["first_step_s"]) / (steps - loop._chunk_steps) * 1e6


@contextlib.contextmanager
def busy_core(busy):
    """A second process spinning on a core while the block runs (when ``busy``)."""
    if not busy:
        yield
        return
    spinner = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        time.sleep(0.5)
        yield
    finally:
        spinner.kill()
        spinner.wait()


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--batches", type=int, nargs="+")
    parser.add_argument("--steps", type=int, help="default: 200 eager, 3000 compiled")
    parser.add_argument("--compiled", action="store_true",
                        help="the compiled loop: one thread against two tiles, idle and busy")
    args = parser.parse_args(argv)
    batches = args.batches or ([64, 128, 256, 1024] if args.compiled
                               else [1, 16, 256, 1024, 4096, 16384])
    steps = args.steps or (3000 if args.compiled else 200)
    label = "2 tiles" if args.compiled else "2 threads"
    print(f"{'B':>6}  {'other load':>10}  {'1 thread us/step':>17}  {label + ' us/step':>18}  2/1")
    for busy in ((False, True) if args.compiled else (False,)):
        for batch in batches:
            times = {1: [], 2: []}
            with busy_core(busy):
                for _ in range(2):
                    for threads in (1, 2):
                        times[threads].append(us_per_step(batch, threads, steps, args.compiled))
            one, two = min(times[1]), min(times[2])
            print(f"{batch:>6}  {'busy core' if busy else 'none':>10}  {one:>17.0f}  {two:>18.0f}"
                  f"  {two / one:.2f}", flush=True)


if __name__ == "__main__":
    main()
