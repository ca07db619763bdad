"""An input matrix known only roughly: linear plants with ``B`` given 30% low, learnt or not.

``python -m benchmarks.input_gain [--n 4 8] [--seeds 8] [--T 30]``: for each
``n`` and seed, the plant ``models.linear.seeded(n, n // 2, seed)`` (its
``C`` unknown, ``f(x) = x``) is learnt online from a unit start with probing
(amplitude 1 until ``T / 2``), the PEE law at gain 5000 with
forgetting ``ell = 0.1`` and the policy improvement (every 2 s), with the
identifier given ``B_nom = 0.7 B``:

* ``learnt``: ``input_set=InputGainSet.relative(B_nom, 0.45)`` (the box holds
  ``B = B_nom / 0.7``), ``B_hat`` learnt with ``C_hat`` and used by the control;
* ``nominal``: ``B_nom`` taken for the truth.

Prints per run the policy's regret ``tr(P_W) / tr(P*) - 1`` on the true plant
(``LinearPlant.policy_regret`` with the controller's input matrix, the truth:
the Riccati cost), ``B_hat``'s relative error, and the worst over the seeds.
"""

from __future__ import annotations

import argparse
import time
import warnings

import numpy as np
import scipy.linalg
import torch

import torchadp as ta
from models import linear
from torchadp.improvement import ModelPolicyImprovement

#: how far below the truth the nominal input matrix is given
GIVEN = 0.7


def run(plant, T: float, learn: bool, dt: float = 1e-2, seed: int = 0):
    """``(regret, B_hat relative error, times improvements were taken)`` of one run."""
    like = dict(dtype=torch.float64)
    n, m = plant.n, plant.m
    B_nom = GIVEN * plant.B
    input_set = ta.InputGainSet.relative(B_nom, 0.45) if learn else None
    ident = ta.Identifier(plant.A, B_nom, plant.regressor().to(**like), k=dt,
                          input_set=input_set)
    # the critic starts at the LQR of what is known: A, with C taken for zero, and B_nom
    P0 = scipy.linalg.solve_continuous_are(plant.A, B_nom, plant.Q, plant.R)
    critic = ta.Critic(plant.critic_basis().to(**like), B_nom, plant.Q, plant.R,
                       W0=linear.quadratic_weights(P0))
    controller = ta.TrackingController(ident, critic)
    law = ta.ParameterEstimationError([ident.C_hat], gain=5000.0, ell=0.1, **ident.bounds)

    def reference(t):
        zero = torch.zeros(t.shape[0], n, **like)
        return zero, zero

    probe = ta.SumOfSinusoids(1.0, (1, m), n_frequencies=8, seed=seed, until=T / 2, **like)
    with warnings.catch_warnings():  # (excitation ends with the probing, as it should)
        warnings.simplefilter("ignore", ta.ExcitationWarning)
        tr = ta.simulate(plant.dynamics(), controller, law, None, torch.ones(1, n, **like), T, dt,
                    reference, probing=probe, record_every=100,
                    policy_improvement=ModelPolicyImprovement(every=2.0))
    B_hat = ident.B_hat[0].numpy()
    regret = plant.policy_regret(critic.W_hat[0].numpy(), B_hat)
    taken = [h["t"] for h in tr.extra.get("improvements", []) if any(h["taken"])]
    return regret, float(np.linalg.norm(B_hat - plant.B) / np.linalg.norm(plant.B)), taken


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, nargs="+", default=[4, 8])
    parser.add_argument("--seeds", type=int, default=8)
    parser.add_argument("--T", type=float, default=30.0)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    for n in args.n:
        for learn in (True, False):
            started, regrets, errors = time.perf_counter(), [], []
            for seed in range(args.seeds):
                regret, error, taken = run(linear.seeded(n, max(1, n // 2), seed), args.T, learn,
                                    seed=seed)
                regrets.append(regret)
                errors.append(error)
                print(f"  seed {seed}: improvements taken at {taken} s", flush=True)
            name = "learnt" if learn else "nominal"
            print(f"n = {n}, m = {max(1, n // 2)}, B {name}: regret per seed "
                  f"{np.round(regrets, 5).tolist()}, worst {max(regrets):.5f}; B_hat rel. error "
                  f"worst {max(errors):.4f} ({time.perf_counter() - started:.0f} s)")


if __name__ == "__main__":
    main()
