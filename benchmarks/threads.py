"""Cost per step of the paper's loop on 1 and 2 intra-op threads, by batch size.

    python -m benchmarks.threads                 # B = 1 ... 16384
    python -m benchmarks.threads --batches 1 1024

Runs each (batch, threads) pair twice, interleaved, so load on a shared
machine falls on both alike; prints microseconds per step and the ratio. A
figure, not a test: the numbers depend on the machine.
"""

from __future__ import annotations

import argparse
import time

from experiments import na2014


def us_per_step(batch, threads, steps):
    settings = dict(na2014.DEFAULTS, scenario="noise-free", noise=0.0, batch=batch,
                    T=steps * na2014.DEFAULTS["dt"], threads=threads)
    loop = na2014.build(settings)
    start = time.perf_counter()
    loop.run()
    return (time.perf_counter() - start) / steps * 1e6


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--batches", type=int, nargs="+",
                        default=[1, 16, 256, 1024, 4096, 16384])
    parser.add_argument("--steps", type=int, default=200)
    args = parser.parse_args(argv)
    print(f"{'B':>6}  {'1 thread us/step':>17}  {'2 threads us/step':>18}  2/1")
    for batch in args.batches:
        times = {1: [], 2: []}
        for _ in range(2):
            for threads in (1, 2):
                times[threads].append(us_per_step(batch, threads, args.steps))
        one, two = min(times[1]), min(times[2])
        print(f"{batch:>6}  {one:>17.0f}  {two:>18.0f}  {two / one:.2f}")


if __name__ == "__main__":
    main()
