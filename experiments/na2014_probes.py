"""Side measurements on the paper's example, behind the claims in docs/results.md.

    python -m experiments.na2014_probes dt [--scenario noise]  # halving dt
    python -m experiments.na2014_probes noise-identifier       # C_hat while noise is on
    python -m experiments.na2014_probes cost                   # closed-loop cost of fixed critics
    python -m experiments.na2014_probes critic                 # critic law, true model frozen
    python -m experiments.na2014_probes compiled               # compiled against eager, 20 s
    python -m experiments.na2014_probes filter-start           # the literal zero filter start
    python -m experiments.na2014_probes admissible             # where W2, W3 are admissible

Each prints its figures; none writes files.
"""

from __future__ import annotations

import argparse
import math
import warnings

import torch

import torchadp as ta
from experiments import na2014 as experiment
from models import na2014 as model


def probe_dt(scenario: str) -> None:
    """The defaults with the critic law at dt = 1e-3 and 5e-4: how much do C_hat and W_hat move?"""
    base = dict(experiment.DEFAULTS, scenario=scenario, noise=experiment.NOISE[scenario],
                critic="law")
    final = []
    for dt in (1e-3, 5e-4):
        tr = experiment.build(dict(base, dt=dt)).run()
        final.append((tr.C_hat[-1], tr.W_hat[-1]))
    (C1, W1), (C2, W2) = final
    print(f"{scenario}, T = {base['T']} s: max |change| of C_hat {(C1 - C2).abs().max():.2e}, "
          f"of W_hat {(W1 - W2).abs().max():.2e} (dt 1e-3 -> 5e-4)")


def probe_compiled() -> None:
    """The experiment's defaults with the critic law, both scenarios, 20 s: compiled against eager."""
    for scenario in ("noise-free", "noise"):
        settings = dict(experiment.DEFAULTS, scenario=scenario, noise=experiment.NOISE[scenario],
                        critic="law")
        eager = experiment.build(settings, compile=False).run()
        compiled = experiment.build(settings, compile=True).run()
        diffs = {name: (getattr(compiled, name) - getattr(eager, name)).abs().max().item()
                 for name in ("x", "u", "C_hat", "W_hat", "excitation_identifier",
                              "excitation_critic")}
        print(f"{scenario}: max |compiled - eager| " + ", ".join(
            f"{name} {value:.1e}" for name, value in diffs.items()))


def probe_filter_start() -> None:
    """The identifier alone from x(0) = [0.5, -0.5]: filters started at the sample or at zero."""
    C = torch.tensor(model.C_TRUE)
    for start in ("sample", "zero"):
        ident = ta.Identifier(model.A, model.B, model.regressor(), k=1e-3, filter_start=start)
        critic = ta.Critic(model.critic_basis(), model.B, model.Q, model.R, W0=[1.0, 1.0, 1.0])
        law = ta.ParameterEstimationError([ident.C_hat], gain=350.0)
        tr = ta.simulate(model.dynamics, ta.TrackingController(ident, critic), law, None,
                         [0.5, -0.5], 3.0, 1e-3, model.reference, record_every=1)
        err = (tr.C_hat[:, 0] - C).flatten(1).norm(dim=1)
        print(f"filter_start={start!r}: ||C_hat - C||_F from {err[0]:.3g}, max in 0.1 s "
              f"{err[:100].max():.3g}, at 3 s {err[-1]:.2g}")


def probe_noise_identifier(seeds: int = 8) -> None:
    """||C_hat - C||_F from 2 to 4 s, while the measurement noise is on."""
    settings = dict(experiment.DEFAULTS, scenario="noise", noise=0.1, batch=seeds, T=4.0)
    tr = experiment.build(settings).run()
    err = (tr.C_hat - torch.tensor(model.C_TRUE)).flatten(2).norm(dim=-1)[tr.t >= 2.0]
    print(f"noise on, {seeds} seeds, 2 to 4 s: ||C_hat - C||_F from {err.min():.3f} "
          f"to {err.max():.3f}")


def _frozen_true_model(W0, batch, gamma2=None):
    ident = ta.Identifier(model.A, model.B, model.regressor(), k=1e-3, C0=model.C_TRUE,
                          batch_size=batch)
    critic = ta.Critic(model.critic_basis(), model.B, model.Q, model.R, W0=W0, batch_size=batch)
    law = None if gamma2 is None else ta.ParameterEstimationError([critic.W_hat], gain=gamma2)
    return ta.TrackingController(ident, critic), law


def probe_cost(radius: float = 0.1, directions: int = 8, T: float = 15.0) -> None:
    """Mean cost J / r^2 of fixed critics, true model, from initial errors of radius r."""
    angles = torch.arange(directions) * (2 * math.pi / directions)
    x0 = torch.tensor([0.0, 1.0]) + radius * torch.stack([angles.cos(), angles.sin()], -1)
    for W in (model.W_STAR, [1.0, 1.0, 1.0], [3.1, -1.8, 1.29]):
        controller, _ = _frozen_true_model(W, directions)
        tr = ta.simulate(model.dynamics, controller, None, None, x0, T, 1e-3, model.reference,
                         record_every=1)
        Wt = torch.tensor(W)
        # ue = -(W2 e1 + 2 W3 e2) for this basis, B and R (the critic's control, eq. 28)
        ue = -(Wt[1] * tr.e[..., 0] + 2 * Wt[2] * tr.e[..., 1])
        J = ((tr.e ** 2).sum(-1) + ue ** 2).sum(0) * 1e-3
        print(f"W = {W}: J / r^2 = {J.mean() / radius ** 2:.3f} (r = {radius}, "
              f"{directions} directions, {T} s)")


def probe_critic(seeds: int = 4, T: float = 12.0) -> None:
    """The critic law alone (identifier frozen at C), from x(0) = xd(0), noise as excitation."""
    controller, law = _frozen_true_model([1.0, 1.0, 1.0], seeds, gamma2=200.0)
    noise = ta.HeldUniformNoise(0.1, 1e-3, T, (seeds, 2), seed=1)
    tr = ta.simulate(model.dynamics, controller, None, law, [0.0, 1.0], T, 1e-3, model.reference,
                     measurement_noise=noise, guard=ta.FaultGuard(on_fault="mask"))
    W3 = tr.W_hat[:, :, 2]
    below = [(W3[:, b] < 0).nonzero() for b in range(seeds)]
    first = [f"{tr.t[i[0, 0]]:.2f} s" if len(i) else "never" for i in below]
    print(f"Gamma2 = 200, {seeds} seeds, {T} s: W3 first below 0 at {first}; "
          f"W3 at {T} s: {[round(v, 3) for v in W3[-1].tolist()]}")


def probe_admissible(points: int = 16) -> None:
    """Which ``(W2, W3)`` give an admissible policy (``policy_cost``), on a grid; ``W1`` acts on none."""
    w2 = torch.linspace(-1.5, 1.5, points, dtype=torch.float64)
    w3 = torch.linspace(0.1, 3.1, points, dtype=torch.float64)
    G2, G3 = torch.meshgrid(w2, w3, indexing="ij")
    W = torch.stack([torch.full_like(G2, 0.5), G2, G3], -1).reshape(-1, 3)
    ok = model.policy_cost(W)[1].reshape(points, points)
    print("admissible (#) over W2 (rows) and W3 (columns "
          f"{w3[0]:.1f} .. {w3[-1]:.1f}, step {w3[1] - w3[0]:.1f}):")
    for i in range(points):
        print(f"  W2 = {w2[i]:+.2f}  " + "".join("#" if v else "." for v in ok[i].tolist()))
    lowest = [float(w3[row.nonzero()[0, 0]]) if row.any() else None for row in ok]
    print(f"lowest admissible W3 per W2 row: {lowest}")


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("probe", choices=["dt", "noise-identifier", "cost", "critic",
                                          "compiled", "filter-start", "admissible"])
    parser.add_argument("--scenario", choices=sorted(experiment.NOISE), default="noise-free")
    args = parser.parse_args(argv)
    torch.set_default_dtype(torch.float64)
    warnings.simplefilter("ignore", ta.ExcitationWarning)
    {"dt": lambda: probe_dt(args.scenario), "noise-identifier": probe_noise_identifier,
     "cost": probe_cost, "critic": probe_critic, "compiled": probe_compiled,
     "filter-start": probe_filter_start, "admissible": probe_admissible}[args.probe]()


if __name__ == "__main__":
    main()
