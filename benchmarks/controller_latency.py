"""The sampled controller's latency on the paper's plant: one call per sample, B = 1.

``python -m benchmarks.controller_latency [--samples 100000] [--eager]
[--improve none thread process] [--realtime] [--features P] [--krylov-dim K|none]``: the
plant (42) is integrated beside the controller (the hardware-in-the-loop demonstration's numpy RK4,
the control held; outside the timed call), and every call ``u =
controller(t, y)`` is timed; ``controller.housekeeping()`` follows each,
untimed, as in a real-time loop (the reference's next block, the excitation
watch and the policy improvement's snapshots and swaps off the control's
path).

``--improve``: the controllers measured, one after the other in this
process, alternated ``--rounds`` times: ``none`` the paper's critic law (no
policy improvement); ``thread`` and ``process`` the experiment's policy
improvement (due every second, no critic law) with its searches in a thread
of this process or in a process of its own. With a policy improvement the
samples of every controller measured keep real time (``--realtime`` is
implied: the worker's search runs in wall time, so a loop faster than real
time would see fewer searches per sample); the figures of the samples taken while a search was under way are
printed apart.

``--features P``: the identifier's regressor is generic instead of the
paper's, ``Polynomial(2, 1) + RandomFourier(2, P - 2)`` (``p = P``; above
:data:`~torchadp.runtime.step.COMPILE_MAX_FEATURES` the compiled sample calls
torch.linalg's solves). ``--krylov-dim``: the identifier law's step in a Krylov space of
``K`` (``'none'``: the dense solve; default the law's ``'auto'``, dense up to 160 rows).
``--least-squares FLOOR``: the identifier law's least-squares form
(``least_squares=FLOOR``, its recursive step above 32 features; ``--recursive
off`` for the dense one), its gain then ``--gain`` in 1/s (default 500).

The calling thread runs on the first core this process may use, the search
on the last (its default ``improve_cores``).

Prints for each: the median, p90, p99, p99.9 and maximum in microseconds,
where the slowest calls fell, and the improvements taken.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np
import torch

import torchadp as ta
from torchadp.bases import Polynomial, RandomFourier
from torchadp.improvement import ModelPolicyImprovement
from experiments.hil import rk4
from models import na2014


def build(compile: bool, dt: float = 1e-3, gamma1: float = 350.0, gamma2: float = 0.2,
          improve_in: str | None = None, features: int | None = None, krylov_dim="auto",
          least_squares: float | None = None, recursive="auto"):
    """The paper's controller with its laws (the experiment's defaults), as a :class:`~torchadp.SampledController`.

    ``improve_in``: with the experiment's policy improvement instead of the critic law,
    its searches in a ``'thread'`` or a ``'process'``; ``features``: a generic regressor of
    that many features (see the module docstring); ``least_squares``, ``recursive``: the
    identifier law's least-squares form (``gamma1`` then its rate).
    """
    regressor = na2014.regressor() if features is None else (
        Polynomial(2, 1) + RandomFourier(2, features - 2, seed=0))
    ident = ta.Identifier(na2014.A, na2014.B, regressor, k=1e-3)
    critic = ta.Critic(na2014.critic_basis(), na2014.B, na2014.Q, na2014.R, W0=[1.0, 1.0, 1.0])
    controller = ta.TrackingController(ident, critic)
    identifier_law = ta.ParameterEstimationError([ident.C_hat], gain=gamma1,
                                                 krylov_dim=krylov_dim,
                                                 least_squares=least_squares, recursive=recursive)
    if improve_in is None:
        return ta.SampledController(controller, identifier_law,
                                    ta.ParameterEstimationError([critic.W_hat], gain=gamma2), dt,
                                    na2014.reference, compile=compile)
    return ta.SampledController(controller, identifier_law, None, dt, na2014.reference,
                                compile=compile, policy_improvement=ModelPolicyImprovement(),
                                improve_in=improve_in)


def measure(controller, samples: int, dt: float = 1e-3, x0=(0.5, -0.3), realtime=False):
    """``(latencies_us, searching, x_final)``: each call's wall time, in microseconds.

    ``searching``: whether a policy improvement's search was under way at each call.
    ``realtime``: call ``i`` is made no earlier than ``i dt`` after the first.
    """
    x = np.array(x0, dtype=np.float64)
    took = np.empty(samples)
    searching = np.zeros(samples, dtype=bool)
    clock = time.perf_counter_ns
    start = clock()
    for i in range(samples):
        if realtime:
            while clock() - start < i * dt * 1e9:
                pass
        searching[i] = controller.searching
        begin = clock()
        u = controller(i * dt, x)
        took[i] = (clock() - begin) * 1e-3
        controller.housekeeping()  # after the control is out, as a real-time loop does
        x = rk4(x, float(u[0, 0]), dt)
    return took, searching, x


def _print_latency(name, took):
    q = np.percentile(took, [50, 90, 99, 99.9])
    print(f"  {name} ({len(took)} calls), us: median {q[0]:.2f}, p90 {q[1]:.2f}, "
          f"p99 {q[2]:.2f}, p99.9 {q[3]:.2f}, max {took.max():.1f}")


def _krylov_dim(text: str):
    """``--krylov-dim``: a positive integer, None for 'none' (the dense step), or 'auto'."""
    if text in ("none", "auto"):
        return None if text == "none" else text
    if not text.isdigit() or int(text) < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, 'none' or 'auto', "
                                         f"got {text!r}")
    return int(text)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=100_000)
    parser.add_argument("--eager", action="store_true", help="the eager sample, not the compiled one")
    parser.add_argument("--improve", nargs="+", choices=("none", "thread", "process"),
                        default=["none"], help="the controllers measured (see above)")
    parser.add_argument("--rounds", type=int, default=1)
    parser.add_argument("--features", type=int, default=None,
                        help="a generic regressor of this many features (>= 3)")
    parser.add_argument("--krylov-dim", type=_krylov_dim, default="auto",
                        help="the identifier law's Krylov space (an int, or 'none' for the "
                             "dense step; default: the law's 'auto')")
    parser.add_argument("--least-squares", type=float, default=None, metavar="FLOOR",
                        help="the identifier law's least-squares form with this floor")
    parser.add_argument("--recursive", choices=("auto", "on", "off"), default="auto",
                        help="its step: recursive (on), dense (off), or the law's choice")
    parser.add_argument("--gain", type=float, default=None,
                        help="the identifier's gain (default 350, with --least-squares 500 1/s)")
    parser.add_argument("--realtime", action="store_true",
                        help="keep real time (implied by a policy improvement)")
    args = parser.parse_args(argv)
    if args.features is not None and args.features < 3:
        parser.error(f"--features must be at least 3, got {args.features}")
    if args.least_squares is not None and not args.least_squares > 0:
        parser.error(f"--least-squares must be > 0, got {args.least_squares}")
    if args.gain is not None and not args.gain > 0:
        parser.error(f"--gain must be > 0, got {args.gain}")
    if args.recursive != "auto" and args.least_squares is None:
        parser.error("--recursive is a step of the least-squares form: give --least-squares")
    gain = args.gain if args.gain is not None else (
        350.0 if args.least_squares is None else 500.0)
    recursive = {"auto": "auto", "on": True, "off": False}[args.recursive]
    torch.set_num_threads(1)
    # every controller of one run keeps the same clock: pacing alone raises the tail
    # (cold caches between samples: p99 8 us back to back, 14 to 27 us in real time)
    realtime = args.realtime or args.improve != ["none"]
    for r in range(args.rounds):
        for mode in args.improve:
            improve_in = None if mode == "none" else mode
            controller = build(compile=not args.eager, gamma1=gain, improve_in=improve_in,
                               features=args.features, krylov_dim=args.krylov_dim,
                               least_squares=args.least_squares, recursive=recursive)
            # the calling thread off the search's core (the last), every controller alike
            cores = os.sched_getaffinity(0)
            os.sched_setaffinity(0, {min(cores)})
            try:
                took, searching, x = measure(controller, args.samples, realtime=realtime)
            finally:
                os.sched_setaffinity(0, cores)
                controller.close()
            rest, searching = took[1:], searching[1:]  # the first call builds or loads the graph
            print(f"round {r + 1}, {'eager' if args.eager else 'compiled'} sample, B = 1, "
                  f"p = {controller.controller.identifier.p}, "
                  f"policy improvement: {mode}; first call {took[0] / 1e3:.1f} ms")
            _print_latency("all", rest)
            if searching.any():
                _print_latency("while a search was under way", rest[searching])
            slow = np.argsort(rest)[-5:][::-1] + 1
            print(f"  slowest samples: {slow.tolist()} "
                  f"({'; '.join(f'{took[i]:.0f}' for i in slow)} us)")
            improved = [round(h["t_taken"], 3) for h in getattr(controller.improvement,
                                                                 "history", [])
                        if any(h["taken"])]
            print(f"  reports: {dict(controller.counts)}; improvements taken at {improved} s; "
                  f"final x = {x.round(4).tolist()}, "
                  f"W_hat = {controller.W_hat[0].round(decimals=4).tolist()}")


if __name__ == "__main__":
    main()
