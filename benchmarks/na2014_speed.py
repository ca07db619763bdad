"""Wall time of the paper's noise-free 20 s run: eager, compiled, and an LSODA solve.

    python -m benchmarks.na2014_speed                       # B = 1, 16, 256, 1024
    python -m benchmarks.na2014_speed --batches 1 --T 20

For each batch size, in one process: the eager loop; the compiled loop twice
(the first run compiles or loads inductor's disk cache, the second builds a
new loop and so pays a trace again); and, for B = 1, the reference a user
would write without torchadp: the same continuous-time equations (plant (42),
filters (4), matrices (5) and (34), laws (7) and (38), the critic learning from
t = 0) in numpy, solved by scipy's LSODA. The library's runs use the
experiment's defaults with the paper's critic law (``--critic law``: critic
gate 0.05, fault guard and excitation watch on; what the policy improvement
adds is ``python -m benchmarks.improvement_cost``); "gate off" repeats the compiled run with the critic learning from t = 0,
the LSODA problem's setting. Prints seconds, microseconds per step and
ratios. Run it twice: the second process shows what a warm cache costs. A
figure, not a test: the numbers depend on the machine and its load.
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np
import torch

from experiments import na2014
from models import na2014 as model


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


def lsoda(T, settings=na2014.DEFAULTS):
    """The noise-free problem as one ODE in numpy, solved by LSODA; ``(wall_s, W(T), C(T))``."""
    from scipy.integrate import solve_ivp

    k, ell, g1, g2 = settings["k"], settings["ell"], settings["gamma1"], settings["gamma2"]
    A, Bm = np.array(model.A), np.array(model.B)
    R = np.array(model.R)
    G = 0.5 * np.linalg.solve(R, Bm.T)  # ue = -grad V(e)^T G^T
    B_pinv = np.linalg.pinv(Bm)

    def f(x):
        c = math.cos(2 * x[0])
        return np.array([x[1], x[1] * (c + 2) ** 2, c])

    def ref(t):
        s, c = math.sin(t), math.cos(t)
        return np.array([s, c + s]), np.array([c, c - s])

    sizes = [("x", 2), ("xf", 2), ("uf", 1), ("ff", 3), ("P1", 9), ("Q1", 6), ("C", 6),
             ("P2", 9), ("Q2", 3), ("W", 3)]
    cuts = np.cumsum([0] + [s for _, s in sizes])

    def unpack(z):
        return {name: z[a:b] for (name, _), a, b in zip(sizes, cuts[:-1], cuts[1:])}

    def rhs(t, z):
        v = unpack(z)
        x, xf, uf, ff = v["x"], v["xf"], v["uf"], v["ff"]
        P1, Q1, C = v["P1"].reshape(3, 3), v["Q1"].reshape(3, 2), v["C"].reshape(3, 2)
        P2, Q2, W = v["P2"].reshape(3, 3), v["Q2"], v["W"]
        xd, xd_dot = ref(t)
        e = x - xd
        us = B_pinv @ (xd_dot - A @ xd - C.T @ f(xd))
        grad = np.array([[2 * e[0], 0.0], [e[1], e[0]], [0.0, 2 * e[1]]])  # d Phi / d e
        ue = -G @ (grad.T @ W)
        u = us + ue
        fx = f(x)
        x_dot = np.array([x[1] - x[0], -0.5 * x[0] + 0.5 * x[1] * ((math.cos(2 * x[0]) + 2) ** 2
                                                                   - 1) + math.cos(2 * x[0])
                          + 2 * u[0]])
        y = (x - xf) / k - A @ xf - Bm @ uf
        e_dot = A @ e + C.T @ (fx - f(xd)) + Bm @ ue
        xi = grad @ e_dot
        theta = e @ e + ue @ R @ ue
        dP1, dQ1 = -ell * P1 + np.outer(ff, ff), -ell * Q1 + np.outer(ff, y)
        dP2, dQ2 = -ell * P2 + np.outer(xi, xi), -ell * Q2 + xi * theta
        dC = -g1 * (P1 @ C - Q1)
        dW = -g2 * (P2 @ W + Q2)
        return np.concatenate([x_dot, (x - xf) / k, (u - uf) / k, (fx - ff) / k, dP1.ravel(),
                               dQ1.ravel(), dC.ravel(), dP2.ravel(), dQ2, dW])

    z0 = np.zeros(cuts[-1])
    x0 = np.array(settings["x0"])
    z0[0:2], z0[2:4] = x0, x0  # x_f(0) = x(0): no x(0)/k spike, as torchadp's default
    z0[cuts[-2]:] = settings["w0"]
    start = time.perf_counter()
    sol = solve_ivp(rhs, (0.0, T), z0, method="LSODA", rtol=1e-8, atol=1e-10)
    wall = time.perf_counter() - start
    v = unpack(sol.y[:, -1])
    return wall, v["W"], v["C"].reshape(3, 2)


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
        ref_wall, W, C = lsoda(args.T)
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
                f"{second:9.2f}", f"{steady:17.3f}", f"{steady / steps * 1e6:7.1f}",
                f"{eager / steady:14.1f}" if eager else f"{'-':>14}",
                f"{ref_wall / steady:14.1f}" if ref_wall and batch == 1 else f"{'-':>14}",
                f"{threads:>7}"]
        print("  ".join(cols))
        if batch == 1:
            gate_off = time_run(1, args.T, True, critic_gate=None)[2]
            print(f"      the same with the critic learning from t = 0 (the LSODA problem): "
                  f"{gate_off:.3f} s without compile, LSODA/compiled {ref_wall / gate_off:.1f}")
    print("1st run: compile or load from the disk cache, then run; 2nd run: a new loop, so a new "
          "trace (the cache serves the rest); 'without compile' scales the run after the first "
          "chunk to the whole run")


if __name__ == "__main__":
    main()
