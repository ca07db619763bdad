"""What the policy improvement adds to the paper's 20 s run: B = 1 and B = 32, side by side.

    python -m benchmarks.improvement_cost
    python -m benchmarks.improvement_cost --batches 1 --scenarios noise-free

For each batch size and scenario, in one process, the experiment's loop
(compiled, its defaults) twice: with ``--critic improvement`` (the default)
and with ``--critic none`` (no critic law, no improvement: ``W_hat`` stays
``W0``). Each is run once to compile (or load the
disk cache) and timed on a second, fresh loop. Prints the loop walls, their
difference, and the time spent inside the improvements (``improvement_s``).
A figure, not a test: the numbers depend on the machine and its load.
"""

from __future__ import annotations

import argparse

import torch

from experiments import na2014


def run(scenario: str, batch: int, critic: str, T: float) -> tuple[float, float]:
    """``(loop wall, improvement_s)`` of a fresh loop of the experiment."""
    _, _, tr, wall = na2014.run_flags(["--scenario", scenario, "--batch", str(batch), "--T", str(T),
                                    "--critic", critic])
    return wall, tr.extra.get("improvement_s", 0.0)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.improvement_cost",
                                description=__doc__.split("\n")[0])
    p.add_argument("--batches", type=int, nargs="+", default=[1, 32])
    p.add_argument("--scenarios", nargs="+", default=["noise-free", "noise"],
                   choices=sorted(na2014.NOISE))
    p.add_argument("--T", type=float, default=20.0)
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    print("scenario    B  loop, improvement  loop, --critic none  added  inside improve()")
    for scenario in args.scenarios:
        for batch in args.batches:
            walls = {}
            for critic in ("improvement", "none"):
                run(scenario, batch, critic, args.T)  # compiles, or loads the disk cache
                walls[critic] = run(scenario, batch, critic, args.T)
            (w_imp, inside), (w_frozen, _) = walls["improvement"], walls["none"]
            print(f"{scenario:10s} {batch:3d}  {w_imp:17.2f} s  {w_frozen:17.2f} s  "
                  f"{w_imp - w_frozen:5.2f} s  {inside:7.2f} s", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
