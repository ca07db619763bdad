"""The sampled critic against a continuous-time solve of the same equations.

    python -m experiments.critic_dt                 # T = 15 s, dt = 1e-3 and 5e-4
    python -m experiments.critic_dt --T 30 --dt 1e-3 5e-4 2.5e-4

The 3-state seeded linear plant of ``models.linear`` (seed 0), identifier and
critic learning together from t = 0 (``k = 1e-3``, ``ell = 1``,
``Gamma1 = 50``, ``Gamma2 = 1000``), ``W_hat(0)`` the weights of ``5 e^T e``,
probing ``0.5 exp(-0.05 t)`` times a sum of 4 sinusoids per input (seed 1),
the sinusoidal reference of ``models.linear``, ``x(0) = 0``. Prints
``||W_hat - W*|| / ||W*||`` and ``||C_hat - C|| / ||C||`` at ``T`` for the
online loop at each ``dt`` and for scipy's LSODA (rtol 1e-8) on the
continuous equations (filters (4), matrices (5) and (34), laws (7) and (38),
the control continuous).
"""

from __future__ import annotations

import argparse
import math

import numpy as np
import torch
from scipy.integrate import solve_ivp

import torchadp as ta
from models import linear

K, ELL, GAMMA1, GAMMA2 = 1e-3, 1.0, 50.0, 1000.0


def _setup():
    plant = linear.seeded(3, seed=0)
    sos = ta.SumOfSinusoids(4.0, (1, 3), n_frequencies=4, seed=1, dtype=torch.float64)
    return plant, sos


def sampled(T: float, dt: float) -> tuple[float, float]:
    """``(w_rel_err, c_rel_err)`` at ``T`` of the online loop at step ``dt``."""
    plant, sos = _setup()
    f64 = {"dtype": torch.float64}
    ident = ta.Identifier(torch.tensor(plant.A, **f64), plant.B, plant.regressor(), k=K)
    critic = ta.Critic(plant.critic_basis(), torch.tensor(plant.B, **f64), plant.Q, plant.R,
                       W0=linear.quadratic_weights(5 * np.eye(3)))
    laws = (ta.ParameterEstimationError([ident.C_hat], gain=GAMMA1, ell=ELL),
            ta.ParameterEstimationError([critic.W_hat], gain=GAMMA2, ell=ELL))
    tr = ta.simulate(plant.dynamics(), ta.TrackingController(ident, critic), *laws,
                     torch.zeros(3, **f64), T, dt, linear.sinusoidal_reference(3),
                     probing=lambda t: 0.5 * math.exp(-0.05 * t) * sos(t),
                     record_every=round(T / dt), excitation_watch=None, compile=False)
    return (float(ta.metrics.relative_error(tr.W_hat, plant.critic_weights())[-1, 0]),
            float(ta.metrics.relative_error(tr.C_hat, plant.C)[-1, 0]))


def continuous(T: float) -> tuple[float, float]:
    """``(w_rel_err, c_rel_err)`` at ``T`` of the continuous equations, by LSODA."""
    plant, sos = _setup()
    n, A, Bm, CT = 3, plant.A, plant.B, plant.C.T
    w, ph = sos.frequencies.numpy(), sos.phases.numpy()[0]
    pairs = [(i, j) for i in range(n) for j in range(i, n)]
    l = len(pairs)
    rate, phase = 1.0 + 0.37 * np.arange(n), np.arange(n)

    def grad(e):  # d Phi / d e of the monomials e_i e_j
        G = np.zeros((l, n))
        for k, (i, j) in enumerate(pairs):
            G[k, i] += e[j]
            G[k, j] += e[i]
        return G

    sizes = [n, n, n, n, n * n, n * n, n * n, l * l, l, l]  # x, xf, uf, ff, P1, Q1, C, P2, Q2, W
    cuts = np.cumsum([0] + sizes)
    Bp, Rinv = np.linalg.pinv(Bm), np.linalg.inv(plant.R)

    def rhs(t, z):
        x, xf, uf, ff, P1, Q1, C, P2, Q2, W = (z[a:b] for a, b in zip(cuts[:-1], cuts[1:]))
        P1, Q1, C, P2 = P1.reshape(n, n), Q1.reshape(n, n), C.reshape(n, n), P2.reshape(l, l)
        xd, xd_dot = 0.5 * np.sin(t * rate + phase), 0.5 * rate * np.cos(t * rate + phase)
        e = x - xd
        G = grad(e)
        ue = -0.5 * Rinv @ Bm.T @ (G.T @ W)
        probe = 0.5 * math.exp(-0.05 * t) * np.sin(t * w + ph).sum(-1)
        u = Bp @ (xd_dot - A @ xd - C.T @ xd) + ue + probe
        y = (x - xf) / K - A @ xf - Bm @ uf
        xi = G @ (A @ e + C.T @ e + Bm @ ue)
        theta = e @ plant.Q @ e + ue @ plant.R @ ue
        return np.concatenate([(A + CT) @ x + Bm @ u, (x - xf) / K, (u - uf) / K, (x - ff) / K,
                               (-ELL * P1 + np.outer(ff, ff)).ravel(),
                               (-ELL * Q1 + np.outer(ff, y)).ravel(),
                               (-GAMMA1 * (P1 @ C - Q1)).ravel(),
                               (-ELL * P2 + np.outer(xi, xi)).ravel(), -ELL * Q2 + xi * theta,
                               -GAMMA2 * (P2 @ W + Q2)])

    z0 = np.zeros(cuts[-1])
    z0[cuts[-2]:] = linear.quadratic_weights(5 * np.eye(n)).numpy()
    z = solve_ivp(rhs, (0.0, T), z0, method="LSODA", rtol=1e-8, atol=1e-10).y[:, -1]
    W, C = z[cuts[-2]:], z[cuts[6]:cuts[7]].reshape(n, n)
    Ws = plant.critic_weights().numpy()
    return (float(np.linalg.norm(W - Ws) / np.linalg.norm(Ws)),
            float(np.linalg.norm(C - plant.C) / np.linalg.norm(plant.C)))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments.critic_dt",
                                     description=__doc__.split("\n")[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--T", type=float, default=15.0, help="horizon in s")
    parser.add_argument("--dt", type=float, nargs="+", default=[1e-3, 5e-4], help="sample steps")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    w, c = continuous(args.T)
    print(f"at T = {args.T} s: continuous (LSODA): w_rel_err {w:.3e}, c_rel_err {c:.3e}")
    for dt in args.dt:
        w, c = sampled(args.T, dt)
        print(f"  online loop, dt = {dt:g}: w_rel_err {w:.3e}, c_rel_err {c:.3e}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
