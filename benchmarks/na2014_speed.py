"""Wall time of the paper's noise-free 20 s run (dt = 1e-3, float64, CPU).

    python -m benchmarks.na2014_speed            # B = 1 and B = 1024, eager
    python -m benchmarks.na2014_speed --compile  # also with torch.compile

Prints seconds per run and microseconds per step. A figure, not a test: the
numbers depend on the machine.
"""

from __future__ import annotations

import argparse
import time

import torch

import torchadp as ta
from experiments import na2014


def build(batch, dtype):
    like = dict(dtype=dtype)
    model = na2014.model
    A, B = torch.tensor(model.A, **like), torch.tensor(model.B, **like)
    ident = ta.Identifier(A, B, model.regressor().to(**like), k=1e-3, batch_size=batch)
    critic = ta.Critic(model.critic_basis().to(**like), B, model.Q, model.R,
                       W0=na2014.DEFAULTS["w0"], batch_size=batch)
    controller = ta.TrackingController(ident, critic)
    return (controller, ta.ParameterEstimationError([ident.C_hat], gain=350.0),
            ta.ParameterEstimationError([critic.W_hat], gain=na2014.DEFAULTS["gamma2"]))


def time_run(batch, compile, T=20.0, dt=1e-3, dtype=torch.float64):
    controller, id_law, critic_law = build(batch, dtype)
    start = time.perf_counter()
    tr = ta.simulate(na2014.model.dynamics, controller, id_law, critic_law, [0.0, 0.0], T, dt,
                     na2014.model.reference, critic_gate=na2014.DEFAULTS["critic_gate"],
                     compile=compile)
    return time.perf_counter() - start, tr.steps


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--compile", action="store_true", help="also time torch.compile")
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 1024])
    parser.add_argument("--T", type=float, default=20.0)
    args = parser.parse_args(argv)
    torch.set_num_threads(torch.get_num_threads())
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, float64, CPU, "
          f"noise-free, T = {args.T} s, dt = 1e-3")
    modes = [False, True] if args.compile else [False]
    for compile in modes:
        for batch in args.batches:
            if compile:  # the first run pays for compiling; time the second
                time_run(batch, True, T=0.01)
            wall, steps = time_run(batch, compile, T=args.T)
            label = "compiled" if compile else "eager"
            print(f"{label:8s} B = {batch:5d}: {wall:7.2f} s  ({wall / steps * 1e6:7.1f} us/step)")


if __name__ == "__main__":
    main()
