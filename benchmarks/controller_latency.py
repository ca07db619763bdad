"""The sampled controller's latency on the paper's plant: one call per sample, B = 1.

``python -m benchmarks.controller_latency [--samples 100000] [--eager]``: the
plant (42) is integrated beside the controller (the hardware-in-the-loop
demonstration's numpy RK4, the control held; outside the timed call), and
every call ``u = controller(t, y)`` is timed; ``controller.housekeeping()``
follows each, untimed, as in a real-time loop (the reference's next block and
the excitation watch off the control's path).
Prints the median, p90, p99, p99.9 and maximum in microseconds, and where
the slowest calls fell.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

import torchadp as ta
from experiments.hil import rk4
from models import na2014


def build(compile: bool, dt: float = 1e-3, gamma1: float = 350.0, gamma2: float = 0.2):
    """The paper's controller with its laws (the experiment's defaults), as a :class:`~torchadp.SampledController`."""
    ident = ta.Identifier(na2014.A, na2014.B, na2014.regressor(), k=1e-3)
    critic = ta.Critic(na2014.critic_basis(), na2014.B, na2014.Q, na2014.R, W0=[1.0, 1.0, 1.0])
    controller = ta.TrackingController(ident, critic)
    return ta.SampledController(controller, ta.ParameterEstimationError([ident.C_hat], gain=gamma1),
                                ta.ParameterEstimationError([critic.W_hat], gain=gamma2), dt,
                                na2014.reference, compile=compile)


def measure(controller, samples: int, dt: float = 1e-3, x0=(0.5, -0.3)):
    """``(latencies_us, x_final)``: each call's wall time, in microseconds."""
    x = np.array(x0, dtype=np.float64)
    took = np.empty(samples)
    clock = time.perf_counter_ns
    for i in range(samples):
        start = clock()
        u = controller(i * dt, x)
        took[i] = (clock() - start) * 1e-3
        controller.housekeeping()  # after the control is out, as a real-time loop does
        x = rk4(x, float(u[0, 0]), dt)
    return took, x


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=100_000)
    parser.add_argument("--eager", action="store_true", help="the eager sample, not the compiled one")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    controller = build(compile=not args.eager)
    took, x = measure(controller, args.samples)
    rest = took[1:]  # the first call builds or loads the graph
    q = np.percentile(rest, [50, 90, 99, 99.9])
    print(f"{'eager' if args.eager else 'compiled'} sample, B = 1, {args.samples} samples: "
          f"first call {took[0] / 1e3:.1f} ms (builds or loads the graph)")
    print(f"latency us: median {q[0]:.2f}, p90 {q[1]:.2f}, p99 {q[2]:.2f}, p99.9 {q[3]:.2f}, "
          f"max {rest.max():.1f} (at sample {rest.argmax() + 1})")
    slow = np.argsort(rest)[-5:][::-1] + 1
    print(f"slowest samples: {slow.tolist()} ({'; '.join(f'{took[i]:.0f}' for i in slow)} us)")
    print(f"reports: {dict(controller.counts)}; final x = {x.round(4).tolist()}, "
          f"W_hat = {controller.W_hat[0].round(decimals=4).tolist()}")


if __name__ == "__main__":
    main()
