"""The paper's example as the numpy/scipy script a researcher writes instead of torchadp.

    python benchmarks/lsoda_na2014.py          # T = 20 s: prints the solve's wall and W(T), C(T)

The noise-free problem of ``python -m experiments.na2014 --critic law``
with the critic learning from t = 0: plant (42), filters (4), matrices (5)
and (34), laws (7) and (38), as one ODE solved by LSODA (rtol 1e-8). It
imports numpy and scipy only, so its process is what such a script costs
(``benchmarks.process_wall`` times it beside the experiment's);
``benchmarks.na2014_speed`` calls :func:`solve` in-process. The constants are
the paper's, written out here as a script would have them (a test holds them
to ``models.na2014`` and the experiment's defaults).
"""

from __future__ import annotations

import math
import sys
import time

import numpy as np
from scipy.integrate import solve_ivp

A = [[-1.0, 1.0], [-0.5, 0.0]]
B = [[0.0], [2.0]]
R = [[1.0]]
#: the experiment's settings this script takes, with their defaults
SETTINGS = {"k": 0.001, "ell": 1.0, "gamma1": 350.0, "gamma2": 0.2, "x0": [0.0, 0.0],
            "w0": [1.0, 1.0, 1.0]}


def solve(T: float = 20.0, k=SETTINGS["k"], ell=SETTINGS["ell"], gamma1=SETTINGS["gamma1"],
          gamma2=SETTINGS["gamma2"], x0=SETTINGS["x0"], w0=SETTINGS["w0"]):
    """The noise-free problem as one ODE, solved by LSODA; ``(wall_s, W(T), C(T))``."""
    g1, g2 = gamma1, gamma2
    Am, Bm, Rm = np.array(A), np.array(B), np.array(R)
    G = 0.5 * np.linalg.solve(Rm, Bm.T)  # ue = -grad V(e)^T G^T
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
        us = B_pinv @ (xd_dot - Am @ xd - C.T @ f(xd))
        grad = np.array([[2 * e[0], 0.0], [e[1], e[0]], [0.0, 2 * e[1]]])  # d Phi / d e
        ue = -G @ (grad.T @ W)
        u = us + ue
        fx = f(x)
        x_dot = np.array([x[1] - x[0], -0.5 * x[0] + 0.5 * x[1] * ((math.cos(2 * x[0]) + 2) ** 2
                                                                   - 1) + math.cos(2 * x[0])
                          + 2 * u[0]])
        y = (x - xf) / k - Am @ xf - Bm @ uf
        e_dot = Am @ e + C.T @ (fx - f(xd)) + Bm @ ue
        xi = grad @ e_dot
        theta = e @ e + ue @ Rm @ ue
        dP1, dQ1 = -ell * P1 + np.outer(ff, ff), -ell * Q1 + np.outer(ff, y)
        dP2, dQ2 = -ell * P2 + np.outer(xi, xi), -ell * Q2 + xi * theta
        dC = -g1 * (P1 @ C - Q1)
        dW = -g2 * (P2 @ W + Q2)
        return np.concatenate([x_dot, (x - xf) / k, (u - uf) / k, (fx - ff) / k, dP1.ravel(),
                               dQ1.ravel(), dC.ravel(), dP2.ravel(), dQ2, dW])

    z0 = np.zeros(cuts[-1])
    x0 = np.array(x0)
    z0[0:2], z0[2:4] = x0, x0  # x_f(0) = x(0): no x(0)/k spike, as torchadp's default
    z0[cuts[-2]:] = w0
    start = time.perf_counter()
    sol = solve_ivp(rhs, (0.0, T), z0, method="LSODA", rtol=1e-8, atol=1e-10)
    wall = time.perf_counter() - start
    v = unpack(sol.y[:, -1])
    return wall, v["W"], v["C"].reshape(3, 2)


if __name__ == "__main__":
    wall, W, C = solve(float(sys.argv[1]) if len(sys.argv) > 1 else 20.0)
    print(f"LSODA solve {wall:.2f} s; W(T) = {np.round(W, 4).tolist()}, "
          f"C(T) = {np.round(C, 4).tolist()}")
