"""Generic bases past two states: nonlinear plants of 4 to 16 states learnt with generic features.

    python -m experiments.generic_scaling --out runs/generic-scaling       # the table
    python -m experiments.generic_scaling --rows converse:8:white-pairwise:3 --seeds 0 1

Each row is ``plant:n:basis[:size]``:

* plants with an exact truth: ``converse`` (``models.converse_hjb``, ``g(x) =
  (cos 2 x1 + 2) B0``) and ``converse-constant`` (constant ``B0``, the drift's
  skew part state-dependent), regulated to zero; their optimal value is
  ``x^T P x``, so the critic's policy has a regret (``policy_regret``) against it;
* ``pendulums`` (``models.coupled_pendulums``, ``n / 2`` pendulums, springs
  between neighbours, a motor on each), tracking each pendulum's swing of
  0.4 rad, phases apart; its dynamics are known but its optimal value is not;
* bases for the identifier's regressor ``f(x)``, the unknown ``C^T f`` learnt as
  a whole: ``exact`` (the plant's own ``f``), ``poly:d`` (all monomials up to
  degree ``d``), ``pairwise:d`` (monomials of at most two inputs,
  ``Polynomial(n, d, interactions=2)``), ``additive:d`` (of one input),
  ``rff:F`` (``Polynomial(n, 1) + RandomFourier(n, F)``, a linear part and
  ``F`` random features of length scale ``--lengthscale``). A ``white-``
  prefix whitens the basis (``Whitened``) on the box's states (below).

The run: ``--T`` s, ``dt = 1e-3``, the identifier's PEE law (7) in its
least-squares form (``ParameterEstimationError(least_squares=--least-squares)``:
every excited direction converges at the rate ``--gamma1``, 500/s, however
weakly excited; ``'none'``: the paper's law with that gain), a long memory
(``ell = 0.02``: the data of the last 50 s or so), ``k = 1e-3``, ``C_hat(0) =
0``, and a probing
sum-of-sinusoids on every input (``max(4, n)`` frequencies, spread log-uniformly
from 0.5 to ``--probe-band`` rad/s, 60 by default, amplitude
``--probe`` each, to ``--probe-until`` of ``T``, faded over 2 s: 0.75 for the regulators, 0.5
for the pendulums, whose tracking is judged). The critic is quadratic
(``l = n(n+1)/2``), starts from ``--w0`` (``identity``: ``e^T e``; ``lqr``:
the LQR of the known linear part, for the pendulums a linearisation with
gravity guessed 20% low and no springs; ``auto``: ``lqr`` for the pendulums,
``identity`` for the others) and is improved by
``ModelPolicyImprovement`` through the identified model, behind the
truth-free gate ``gate_on='residual'`` (the model's prediction residual on
the law's data below ``--gate``). The loop is compiled (``--compile``).

Judged, per seed (``--seeds``: the plant's draw for ``converse``, the probing
phases for ``pendulums``):

* ``tube_err``: the identified model's relative error ``||C_hat^T f(x) -
  C^T f_true(x)|| / ||C^T f_true(x)||`` (root of sums over the set) on the
  states the run visited after ``T/4``, each moved by ``N(0, 0.05^2)``:
  what the run could learn; ``box_err`` the same on states drawn uniformly
  in a box of half-width ``--box`` around the reference (for the pendulums at
  random reference times): how far it carries;
* ``regret``: ``J(W_hat) / V* - 1`` on the true plant from 64 starts of radius
  0.5 (``ConverseHJBPlant.policy_regret``), with ``regret_w0`` the initial
  guess's;
* ``e_rms_rel``: the tracking error's rms over the last 5 s over the
  reference's rms (regulation: the error's rms itself);
* ``improvements``: weights taken by the policy improvement; ``steps_per_s``
  after the first chunk (its build is ``first_chunk_s``), the improvement's
  searches included.

Writes ``OUT/summary.json`` (``rows``, one per row and seed) and a table on
stdout, the median and worst over seeds; with ``--tb``, TensorBoard charts of
each run under ``OUT/tb``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
import scipy.linalg
import torch

import torchadp as ta
from models import converse_hjb
from models.coupled_pendulums import CoupledPendulums, swinging_reference
from models.linear import quadratic_weights
from torchadp import metrics
from torchadp.bases import Polynomial, RandomFourier, Whitened
from torchadp.improvement import ModelPolicyImprovement
from torchadp.utils.threads import intra_op

from ._cli import COMPILE, Parser, number_or_none, remove_new
from .scaling import _zero_reference

PLANTS = ("converse", "converse-constant", "pendulums")
FAMILIES = ("exact", "poly", "pairwise", "additive", "rff")
#: the default table
TABLE = ("converse:4:exact", "converse:4:white-pairwise:3", "converse:8:exact",
         "converse:8:white-pairwise:3", "converse:8:white-rff:256",
         "converse-constant:8:white-pairwise:3", "converse:16:white-pairwise:3",
         "pendulums:8:exact", "pendulums:8:white-pairwise:3", "pendulums:8:white-rff:256")
DEFAULTS = dict(T=40.0, dt=1e-3, k=1e-3, ell=0.02, gamma1=500.0, least_squares=1e-10, probe=0.1,
                probe_band=60.0, probe_until=None, box=0.4, lengthscale=1.5, gate=0.05, w0="auto",
                compile="on", tube=0.05)
ROW_KEYS = ("row", "p", "l", "tube_err", "box_err", "regret", "regret_w0", "e_rms_rel",
            "improvements", "steps_per_s")


def parse_row(text: str) -> tuple:
    """``(plant, n, family, size, white)`` of ``plant:n:basis[:size]``; ``ValueError`` if bad."""
    parts = text.split(":")
    if len(parts) not in (3, 4):
        raise ValueError(f"a row is plant:n:basis[:size], got {text!r}")
    plant, n, basis = parts[:3]
    if plant not in PLANTS:
        raise ValueError(f"a row's plant must be one of {PLANTS}, got {plant!r}")
    if not n.isdigit() or int(n) < 2 or (plant == "pendulums" and int(n) % 2):
        raise ValueError(f"a row's n must be an integer >= 2 (even for pendulums), got {n!r}")
    white = basis.startswith("white-")
    family = basis[len("white-"):] if white else basis
    if family not in FAMILIES:
        raise ValueError(f"a row's basis must be one of {FAMILIES}, with or without 'white-', "
                         f"got {basis!r}")
    size = parts[3] if len(parts) == 4 else None
    if family != "exact" and (size is None or not size.isdigit() or int(size) < 1):
        raise ValueError(f"basis {family!r} needs a positive size (degree or features), got "
                         f"{text!r}")
    return plant, int(n), family, None if size is None else int(size), white


def make_plant(plant: str, n: int, seed: int):
    """The row's plant model: a seeded converse-HJB plant (``spread=0.5``) or the pendulums."""
    if plant == "pendulums":
        return CoupledPendulums(pendulums=n // 2)
    return converse_hjb.seeded(n, seed=seed, input_gain="state" if plant == "converse"
                               else "constant", spread=0.5)


def box_states(reference, T, half_width, count=2000, seed=0):
    """``count`` states uniform in ``xd(t) +- half_width``, ``t`` uniform in ``[0, T]``."""
    g = torch.Generator().manual_seed(seed)
    t = T * torch.rand(count, generator=g, dtype=torch.float64)
    xd = reference(t)[0]
    return xd + half_width * (2 * torch.rand(xd.shape, generator=g, dtype=torch.float64) - 1)


def tube_states(x, spread, count=2000, seed=0):
    """``count`` of the visited states ``x (K, n)``, each moved by ``N(0, spread^2)``."""
    g = torch.Generator().manual_seed(seed)
    pick = torch.randint(len(x), (count,), generator=g)
    return x[pick] + spread * torch.randn(count, x.shape[1], generator=g, dtype=x.dtype)


def make_basis(plant_model, n, family, size, white, states, lengthscale, seed):
    """The row's regressor (see the module docstring), whitened on ``states`` if ``white``."""
    if family == "exact":
        basis = plant_model.regressor()
    elif family == "poly":
        basis = Polynomial(n, size)
    elif family == "pairwise":
        basis = Polynomial(n, size, interactions=2)
    elif family == "additive":
        basis = Polynomial(n, size, interactions=1)
    else:
        basis = Polynomial(n, 1) + RandomFourier(n, size, lengthscale=lengthscale, seed=seed)
    basis = basis.to(states.dtype)
    return Whitened(basis, states) if white else basis


def model_error(C_hat, basis, truth, states) -> float:
    """``||C_hat^T f(x) - truth(x)|| / ||truth(x)||`` over ``states`` (root of sums); NaN
    without states."""
    if states is None:
        return math.nan
    with torch.no_grad():
        pred, true = basis(states) @ C_hat, truth(states)
    return float((pred - true).norm() / true.norm())


def _reference(plant, n):
    return swinging_reference(n // 2) if plant == "pendulums" else _zero_reference(n)


def _w0(plant, model, settings):
    n = model.n
    if settings["w0"] == "identity" or (settings["w0"] == "auto" and plant != "pendulums"):
        return quadratic_weights(np.eye(n))
    if plant == "pendulums":
        return model.lqr_weights(a_guess=0.8 * model.a)
    gain = 3.0 if plant == "converse" else 1.0  # g(0) = s(0) B0
    return quadratic_weights(scipy.linalg.solve_continuous_are(model.A, gain * model.B0,
                                                               model.Q, model.R))


def run_row(spec: str, seed: int, settings: dict, logger: ta.Logger | None = None) -> dict:
    """One row's run for one seed: its figures (see the module docstring); ``logger``: the
    loop's charts (convergence, excitation, estimates) of the run."""
    plant, n, family, size, white = parse_row(spec)
    f64 = {"dtype": torch.float64}
    model = make_plant(plant, n, seed)
    reference = _reference(plant, n)
    T = settings["T"]
    box = box_states(reference, T, settings["box"], seed=seed + 100)
    basis = make_basis(model, n, family, size, white, box, settings["lengthscale"], seed)
    B = model.input_gain() if plant != "pendulums" else torch.tensor(model.B, **f64)
    Q = torch.tensor(getattr(model, "Q", np.eye(n)), **f64)
    R = getattr(model, "R", np.eye(model.m))
    ident = ta.Identifier(torch.tensor(model.A, **f64), B, basis, k=settings["k"])
    critic = ta.Critic(Polynomial(n, 2, min_degree=2), B, Q, R, W0=_w0(plant, model, settings))
    controller = ta.TrackingController(ident, critic)
    law = ta.ParameterEstimationError([ident.C_hat], gain=settings["gamma1"], ell=settings["ell"],
                                      least_squares=settings["least_squares"])
    improvement = ModelPolicyImprovement(gate=settings["gate"], gate_on="residual")
    frequencies = max(4, n)
    until = (settings["probe_until"] or (0.5 if plant == "pendulums" else 0.75)) * T
    band = settings["probe_band"]  # None: SumOfSinusoids' own, 0.5 to 10 rad/s, jittered
    probe = ta.SumOfSinusoids(settings["probe"] * frequencies, (1, model.m),
                              frequencies=None if band is None else np.geomspace(
                                  0.5, band, frequencies),
                              n_frequencies=frequencies, seed=seed + 1, until=until,
                              fade_time=min(2.0, until), **f64)
    x0 = reference(torch.zeros(1, **f64))[0][0]
    loop = ta.OnlineLoop(model.dynamics(), controller, law, None, x0, T, settings["dt"],
                         reference, probing=probe, record_every=10, excitation_watch=None,
                         logger=logger, log_every=100,
                         compile=COMPILE[settings["compile"]], policy_improvement=improvement)
    start = time.perf_counter()
    diverged = None
    try:
        tr = loop.run()
    except ta.Divergence as err:
        tr, diverged = err.trajectory, err.time
    wall = time.perf_counter() - start
    first = tr.extra.get("first_step_s", 0.0)
    done = loop._chunk_steps or 1
    C_hat = ident.C_hat.detach()[0]
    x = tr.x[:, 0]
    visited = x[tr.t >= T / 4]
    # (a run that diverged before T / 4 visited nothing to measure)
    tube = tube_states(visited, settings["tube"], seed=seed + 200) if len(visited) else None
    xd_rms = float(reference(tr.t)[0].square().sum(-1).mean().sqrt())
    e_rms = float(metrics.rms_last(tr.t, tr.e, 5.0)[0])
    W_hat = critic.W_hat.detach()[0]
    regret = regret_w0 = None
    if plant != "pendulums":
        regret, regret_w0 = model.policy_regret(torch.stack([W_hat, tr.W_hat[0, 0]]))
    taken = sum(int(any(h["taken"])) for h in improvement.history)
    return {"row": spec, "seed": seed, "plant": plant, "n": n, "p": basis.n_features,
            "l": n * (n + 1) // 2,
            "tube_err": model_error(C_hat, basis, model.unknown_part, tube),
            "box_err": model_error(C_hat, basis, model.unknown_part, box),
            "regret": regret, "regret_w0": regret_w0,
            "e_rms_rel": e_rms / xd_rms if xd_rms > 0 else e_rms,
            "improvements": taken,
            "prediction_residual": float(law.prediction_residual()[0]),
            "steps_per_s": (tr.steps - done) / max(wall - first, 1e-12),
            "first_chunk_s": first, "wall_s": wall, "diverged_at_s": diverged}


#: the worst of a figure over seeds: the fewest improvements, the slowest steps; the most else
WORST = {"improvements": min, "steps_per_s": min}


def _fmt(key, values):
    values = [v for v in values if v is not None]
    if not values:
        return "-"
    worst = WORST.get(key, max)(values)
    med = float(np.median(values))
    if key in ("p", "l") or len(values) == 1:
        return f"{values[0]}" if key in ("p", "l", "improvements") else f"{med:.3g}"
    if key == "improvements":
        return f"{int(med)} ({worst})"
    return f"{med:.3g} ({worst:.3g})"


def table(rows: list[dict]) -> str:
    """Median over seeds, the worst in brackets (:data:`WORST`)."""
    lines = [" ".join(f"{k:>18}" if k != "row" else f"{k:<38}" for k in ROW_KEYS)]
    for spec in dict.fromkeys(r["row"] for r in rows):
        mine = [r for r in rows if r["row"] == spec]
        cells = [f"{spec:<38}"] + [f"{_fmt(k, [r[k] for r in mine]):>18}" for k in ROW_KEYS[1:]]
        lines.append(" ".join(cells))
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    d = DEFAULTS
    p = Parser(prog="python -m experiments.generic_scaling", description=__doc__.split("\n")[0],
               formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--rows", nargs="+", default=list(TABLE), help="rows plant:n:basis[:size]")
    p.add_argument("--seeds", type=int, nargs="+", default=[0], help="seeds of each row")
    p.add_argument("--T", type=float, default=d["T"], help="horizon in s")
    p.add_argument("--gamma1", type=float, default=d["gamma1"], help="identifier gain (7)")
    p.add_argument("--least-squares", type=number_or_none, default=d["least_squares"],
                   metavar="DELTA",
                   help="the identifier law in its least-squares form (ParameterEstimationError"
                        "(least_squares=DELTA)), --gamma1 then a rate in 1/s; 'none': the "
                        "paper's law, --gamma1 its gain")
    p.add_argument("--ell", type=float, default=d["ell"],
                   help="forgetting rate of (5): the law's data span about 1 / ell s")
    p.add_argument("--probe", type=float, default=d["probe"],
                   help="probing amplitude of each sinusoid (max(4, n) per input)")
    p.add_argument("--probe-band", type=number_or_none, default=d["probe_band"], metavar="W",
                   help="the probing's frequencies spread log-uniformly over [0.5, W] rad/s "
                        "('none': SumOfSinusoids' own, 0.5 to 10 rad/s, jittered; at 16 "
                        "states too narrow to identify)")
    p.add_argument("--probe-until", type=float, default=d["probe_until"],
                   help="the probing ends at this fraction of --T (faded over 2 s); default "
                        "0.75 for the regulators, 0.5 for the pendulums (whose tracking is "
                        "judged over the last 5 s)")
    p.add_argument("--box", type=float, default=d["box"], help="half-width of the held-out box")
    p.add_argument("--lengthscale", type=float, default=d["lengthscale"],
                   help="random features' length scale")
    p.add_argument("--gate", type=float, default=d["gate"],
                   help="prediction residual below which the policy improvement runs")
    p.add_argument("--w0", choices=("auto", "identity", "lqr"), default=d["w0"],
                   help="the critic's initial weights ('auto': lqr for the pendulums, identity "
                        "for the converse-HJB plants, whose known part's LQR ignores a "
                        "destabilising unknown part)")
    p.add_argument("--compile", choices=sorted(COMPILE), default=d["compile"],
                   help="the loop compiled ('on'), eager ('off') or as OnlineLoop decides")
    p.add_argument("--tb", action="store_true",
                   help="TensorBoard charts of each run under OUT/tb/<plant>-<n>-<basis>-seed<k> "
                        "(the loop's convergence and excitation charts: truth-free)")
    p.add_argument("--out", default="runs/generic-scaling", help="output directory")
    return p


def main(argv=None) -> int:
    """The command. Packages a row asks for (``--compile auto``) start building when the
    command ends, not when the row's loop does: beside its held-out figures and the
    next rows they would slow them (:func:`torchadp.aot.deferred`)."""
    # each row is one run (B = 1): its loop takes one thread ('auto'), and so does what is
    # outside it. The true plant's regret at torch's default threads beside a background
    # package build took 29 s, its two threads waiting on the busy core for each other
    with ta.aot.deferred(), intra_op(1):
        return _main(argv)


def _main(argv) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    settings = {**DEFAULTS, **{k: getattr(args, k) for k in (
        "T", "gamma1", "ell", "least_squares", "probe", "probe_band", "probe_until", "box",
        "lengthscale", "gate", "w0", "compile")}}
    out = Path(args.out)
    before = set(out.rglob("*")) if out.exists() else None
    rows = []
    try:
        for key in ("T", "gamma1", "ell", "probe", "probe_until", "box", "lengthscale", "gate",
                    "least_squares", "probe_band"):
            if settings[key] is not None:
                ta.positive_float("--" + key.replace("_", "-"), settings[key])
        for spec in args.rows:
            parse_row(spec)
        out.mkdir(parents=True, exist_ok=True)
        for spec in args.rows:
            for seed in args.seeds:
                logger = ta.TensorBoardLogger(
                    out / "tb" / f"{spec.replace(':', '-')}-seed{seed}") if args.tb else None
                try:
                    rows.append(run_row(spec, seed, settings, logger))
                finally:
                    if logger is not None:
                        logger.finalize()
                r = rows[-1]
                print(f"{spec} seed {seed}: " + ", ".join(
                    f"{k} {r[k]:.3g}" if isinstance(r[k], float) else f"{k} {r[k]}"
                    for k in ROW_KEYS[1:]), flush=True)
    except ValueError as err:
        remove_new(out, before)
        sys.stderr.write(f"{parser.prog}: error: {err}\n")
        return 2
    (out / "summary.json").write_text(json.dumps({"settings": settings, "rows": rows}, indent=2))
    print(table(rows))
    print(f"wrote {out / 'summary.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
