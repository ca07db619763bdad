"""Generic basis learning: the paper's plant controlled without knowing its regressor ``f(x)``.

    python -m experiments.generic_bases --out runs/generic            # the whole table
    python -m experiments.generic_bases --basis rbf --features 64 --out runs/rbf64

The paper's plant (42), its reference and cost; the identifier's regressor
``f(x)`` is a generic basis of the state instead of the true one:

* ``poly``: all monomials of ``x1``, ``x2`` up to a degree (with the constant),
  ``--features`` the degree's count (10, 15, 21, 28 for degrees 3 to 6);
* ``rbf``: Gaussian RBFs on a square grid over ``[-2, 2]^2`` (width: the grid
  spacing), ``--features`` a square (25, 64, 144);
* ``rff``: random Fourier features (length scale 1, ``--seed``); their
  ``sqrt(2 / F)`` scale is undone in the gain (``Gamma1 F / 2``), so each
  feature counts as the others do;
* ``poly+rbf``: degree 4 and an 8 x 8 grid (79 features);
* ``exact``: the true regressor, the reference row.

Every row runs the same task: ``C_hat(0) = 0``, ``Gamma1 = 350`` (the paper's),
``ell = 1``, ``k = 1e-3``, ``dt = 1e-3``, ``T = 40 s``, clean measurements and a
sum-of-sinusoids probing signal on the input (8 sinusoids, bound 2, until 25 s,
faded over 1 s), so the last 5 s (``e_rms_last_5s``) show the tracking
without it. The critic is held at ``W(0) = [1, 1, 1]`` (no critic law), so the
rows differ by their regressor alone. ``C`` has no meaning for a generic
basis; the identifier is judged by what it predicts: on a held-out run (the
learnt model frozen, a different reference ``x1d = 0.8 sin(1.3 t + 0.5)``,
``x2d = x1d' + x1d``, from ``x(0) = [0.5, -0.5]``, 10 s) the relative
derivative error ``||x' - (A x + B u + C_hat^T f(x))|| / ||x'||`` (root of
sums of squares over the run's samples, ``x'`` the true plant's), and by the
closed loop: ``e_rms_last_5s`` and the cost ``int e^T Q e + u^T R u dt`` of
the training run. ``lambda_min_P1`` is the excitation at the end,
``lambda_min_P1_rel`` the same over ``lambda_max(P1)``, and
``excited_directions`` the number of eigenvalues of ``P1`` above ``1e-8``
of the largest: the directions the law can correct.

The critic basis too (``--critic``): with the exact regressor, the critic
learns in the probing scenario of ``experiments.na2014`` (20 s, its gains
``Gamma1 = 3000``, ``Gamma2 = 1``, learning from ``t = 0``, and its projection
of the quadratic weights ``W2``, ``W3``; the other weights free) in the paper's
quadratic basis, in all monomials of degree 2
to 4 of ``e`` (12), and in the quadratic basis plus a 5 x 5 RBF grid over
``[-1, 1]^2`` centred so each RBF has zero value and gradient at ``e = 0``
(28; a plain RBF would make ``ue(0) != 0``); each is judged by the cost of its
policy, ``J(W_hat)`` (``models.na2014.policy_cost``) and the regret against
``J(W_best)`` of the quadratic basis.

Writes ``OUT/summary.json`` (``rows``: ``basis``, ``features``,
``heldout_rel_err``, ``e_rms_last_5s``, ``cost``, ``wall_s``, ...;
``critic_rows``), a table on stdout, ``OUT/generic_bases.png`` and
TensorBoard runs side by side under ``OUT/tb/<basis>-<features>``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import torch

import torchadp as ta
from models import na2014 as model
from torchadp import metrics
from torchadp.bases import Custom, GaussianRBF, Polynomial, RandomFourier

from . import _trial
from ._cli import Parser, optional_figure, remove_new, save_figure

FAMILIES = ("exact", "poly", "rbf", "rff", "poly+rbf")
#: the default table: (family, features) of every row
TABLE = (("exact", 3), ("poly", 10), ("poly", 15), ("poly", 21), ("poly", 28), ("rbf", 25),
         ("rbf", 64), ("rbf", 144), ("rff", 50), ("rff", 100), ("rff", 200), ("poly+rbf", 79))
CRITICS = ("quadratic", "poly4", "quadratic+rbf")
DEFAULTS = dict(T=40.0, dt=1e-3, k=1e-3, ell=1.0, gamma1=350.0, probe_amplitude=2.0,
                probe_until=25.0, seed=0, heldout_T=10.0, critic_T=20.0)
#: an eigenvalue of P1 above this fraction of the largest counts as an excited direction
EXCITED = 1e-8
POLY_SIZES = {math.comb(d + 2, 2): d for d in range(1, 9)}  # features -> degree (2 states)


def _run_flags(p):
    """The flags of a row's run, the command's and a trial's."""
    p.add_argument("--T", type=float, default=DEFAULTS["T"], help="horizon in s")
    p.add_argument("--ell", type=float, default=DEFAULTS["ell"],
                   help="forgetting rate of the identifier's filtered matrices (5)")
    p.add_argument("--heldout-T", type=float, default=DEFAULTS["heldout_T"],
                   help="length of the held-out run in s")
    p.add_argument("--seed", type=int, default=DEFAULTS["seed"],
                   help="seed of the random features and the probing phases")
    return p


def build_parser() -> argparse.ArgumentParser:
    p = Parser(prog="python -m experiments.generic_bases", description=__doc__.split("\n")[0],
               formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--basis", choices=FAMILIES, default=None,
                   help="regressor family of one row (default: the whole table)")
    p.add_argument("--features", type=int, default=None,
                   help="its size (poly: 10, 15, 21, 28, ...; rbf: a square; rff: any)")
    p.add_argument("--critic", nargs="*", choices=CRITICS, default=None,
                   help="critic bases to judge (default: all with the table, none with --basis)")
    _run_flags(p)
    p.add_argument("--out", default="runs/generic", help="output directory")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figure")
    return p


def trial_parser() -> argparse.ArgumentParser:
    """A trial's parameters (:mod:`experiments._trial`): one row, of the table or of the critics."""
    p = Parser(prog="experiments.generic_bases trial")
    p.add_argument("--basis", choices=FAMILIES, default="exact", help="regressor family")
    p.add_argument("--features", type=int, default=None, help="its size (exact: 3)")
    p.add_argument("--critic", choices=CRITICS, default=None,
                   help="a critic row in this basis instead of a regressor row")
    return _run_flags(p)


def _settings(T, ell, heldout_T, seed) -> dict:
    for flag, value in (("--T", T), ("--ell", ell), ("--heldout-T", heldout_T)):
        if not (math.isfinite(value) and value > 0):
            raise ValueError(f"{flag} must be a finite number > 0, got {value}")
    return {**DEFAULTS, "T": T, "ell": ell, "seed": seed, "heldout_T": heldout_T}


def trial_settings(config: dict) -> tuple:
    """``(row, settings)`` of a trial's ``config``: ``('critic', name)`` or ``(family, features)``.

    ``ValueError`` names a bad parameter or value.
    """
    args = _trial.parse(trial_parser(), config)
    settings = _settings(args.T, args.ell, args.heldout_T, args.seed)
    if args.critic is not None:
        return ("critic", args.critic), settings
    features = 3 if args.features is None and args.basis == "exact" else args.features
    if features is None:
        raise ValueError(f"basis {args.basis!r} needs features")
    regressor(args.basis, features, args.seed)
    return (args.basis, features), settings


def trial(config: dict, report, log_dir=None) -> dict:
    """One row of ``config`` as a trial of a sweep: the figures :func:`identifier_row` or
    :func:`critic_row` gives (``wall_s`` among them), with ``diverged``, ``diverged_at_s``.

    A regressor row reports ``time_s`` and ``e_rms_last_5s`` (so far) every
    simulated second, a critic row ``time_s``.
    """
    (family, which), settings = trial_settings(config)

    def progress(loop):
        if loop.step < loop.N:
            tr = loop.recorded()
            report({"time_s": loop.time} if family == "critic" else
                   {"time_s": loop.time,
                    "e_rms_last_5s": metrics.rms_last(tr.t, tr.e, 5.0)[0].item()})

    if family == "critic":
        row = critic_row(which, settings, callback=progress)
        return {**row, "diverged": row["diverged_at_s"] is not None,
                "time_s": row["diverged_at_s"] or settings["critic_T"]}
    logger = None if log_dir is None else ta.TensorBoardLogger(log_dir)
    try:
        row = identifier_row(family, which, settings, logger, callback=progress)
    except ta.Divergence as err:
        return {"basis": family, "features": which, "diverged": True,
                "diverged_at_s": err.time, "time_s": err.time}
    finally:
        if logger is not None:
            logger.finalize()
    return {**row, "diverged": False, "diverged_at_s": None, "time_s": settings["T"]}


def regressor(family: str, features: int, seed: int = 0):
    """The identifier's regressor for a row (float64), and the factor on ``Gamma1`` it takes."""
    reg, scale = _regressor(family, features, seed)
    return reg.to(torch.float64), scale


def _regressor(family, features, seed):
    if family == "exact":
        return model.regressor(), 1.0
    if family == "poly":
        if features not in POLY_SIZES:
            raise ValueError(f"--features for poly must be the size of a full degree, one of "
                             f"{sorted(POLY_SIZES)}, got {features}")
        return Polynomial(2, degree=POLY_SIZES[features], min_degree=0), 1.0
    if family == "rbf":
        side = math.isqrt(features)
        if side * side != features or side < 2:
            raise ValueError(f"--features for rbf must be a square >= 4, got {features}")
        return GaussianRBF.grid([-2.0, -2.0], [2.0, 2.0], side), 1.0
    if family == "rff":
        if features < 1:
            raise ValueError(f"--features must be a positive integer, got {features}")
        return RandomFourier(2, features, lengthscale=1.0, seed=seed), features / 2
    if family == "poly+rbf":
        if features != 79:
            raise ValueError(f"--features for poly+rbf is 79 (degree 4 and an 8 x 8 grid), "
                             f"got {features}")
        return Polynomial(2, degree=4, min_degree=0) + GaussianRBF.grid([-2, -2], [2, 2], 8), 1.0
    raise ValueError(f"--basis must be one of {FAMILIES}, got {family!r}")


def heldout_reference(t):
    """``x1d = 0.8 sin(1.3 t + 0.5)``, ``x2d = x1d' + x1d`` (so ``x1' = -x1 + x2`` tracks it)."""
    a, w, ph = 0.8, 1.3, 0.5
    s, c = torch.sin(w * t + ph), torch.cos(w * t + ph)
    x1, d1, dd1 = a * s, a * w * c, -a * w * w * s
    return torch.stack([x1, d1 + x1], -1), torch.stack([d1, dd1 + d1], -1)


F64 = {"dtype": torch.float64}


def _modules(reg, C0=None, critic_basis=None, W0=(1.0, 1.0, 1.0)):
    A, B = torch.tensor(model.A, **F64), torch.tensor(model.B, **F64)
    ident = ta.Identifier(A, B, reg, k=DEFAULTS["k"], C0=C0)
    critic = ta.Critic(critic_basis or model.critic_basis(), B, model.Q, model.R, W0=list(W0))
    return ta.TrackingController(ident, critic)


def heldout_error(reg, C_hat, settings: dict) -> float:
    """``||x' - (A x + B u + C_hat^T f(x))|| / ||x'||`` over the held-out run.

    The model ``C_hat (p, 2)`` in the regressor ``reg`` is frozen in the
    controller (the critic at ``W(0)``), which tracks :func:`heldout_reference`
    from ``x(0) = [0.5, -0.5]`` for ``settings['heldout_T']`` s; ``x'`` is the
    true plant's at each recorded sample (its held control), the norms are
    over all of them.
    """
    frozen = _modules(reg, C0=C_hat.clone())
    held = ta.simulate(model.dynamics, frozen, None, None, [0.5, -0.5], settings["heldout_T"],
                       settings["dt"], heldout_reference, excitation_watch=None, record_every=10)
    x, u = held.x[:, 0], held.u[:, 0]
    x_dot = model.dynamics(x, u)
    model_dot = frozen.identifier.drift(x) + frozen.identifier.input_effect(u)
    return ((x_dot - model_dot).norm() / x_dot.norm()).item()


def identifier_row(family: str, features: int, settings: dict, logger=None,
                   callback=None) -> dict:
    """Train the identifier with one regressor, then judge it on the held-out run.

    ``callback``: the training loop's (:class:`~torchadp.OnlineLoop`), every simulated second.
    """
    reg, scale = regressor(family, features, settings["seed"])
    controller = _modules(reg)
    ident = controller.identifier
    law = ta.ParameterEstimationError([ident.C_hat], gain=settings["gamma1"] * scale,
                                      ell=settings["ell"])
    T = settings["T"]
    until = min(settings["probe_until"], T)
    probe = ta.SumOfSinusoids(settings["probe_amplitude"], (1, 1), n_frequencies=8,
                              seed=settings["seed"], until=until, fade_time=min(1.0, until),
                              **F64)
    start = time.perf_counter()
    tr = ta.simulate(model.dynamics, controller, law, None, [0.0, 0.0], T, settings["dt"],
                     model.reference, probing=probe, excitation_watch=None, record_every=10,
                     compile="auto", callback=callback)
    wall = time.perf_counter() - start
    lam_min, lam_max = (v.item() for v in law.eigenvalue_range())
    ev = torch.linalg.eigvalsh(law.filtered_matrices()[0][0])
    e = tr.x - tr.xd
    row = {"basis": family, "features": reg.n_features,
           "heldout_rel_err": heldout_error(reg, ident.C_hat.detach()[0], settings),
           "e_rms_last_5s": metrics.rms_last(tr.t, e, 5.0)[0].item(),
           "cost": metrics.tracking_cost(tr.t, e, tr.u, model.Q, model.R)[0].item(),
           "lambda_min_P1": lam_min,
           "lambda_min_P1_rel": lam_min / lam_max if lam_max > 0 else 0.0,
           "excited_directions": int((ev > EXCITED * ev.max()).sum()),
           "gamma1": settings["gamma1"] * scale, "wall_s": wall}
    if logger is not None:
        for i in range(0, len(tr.t), 10):
            logger.log_metrics({"time_s": float(tr.t[i]),
                                "tracking/e_norm": float(e[i, 0].norm())}, step=i * 10)
        logger.log_hyperparams({"basis": family, "features": reg.n_features},
                               {f"final/{k}": row[k] for k in ("heldout_rel_err",
                                                               "e_rms_last_5s", "cost")})
    return row


def centred_rbf(points: int = 5, lower=-1.0, upper=1.0) -> Custom:
    """RBFs of ``e`` minus their value and gradient at 0, so the value has a minimum there."""
    rbf = GaussianRBF.grid([lower, lower], [upper, upper], points).to(**F64)
    zero = torch.zeros(1, 2, **F64)
    phi0, grad0 = rbf(zero)[0], rbf.jacobian(zero)[0]  # (F,), (F, 2)

    def fn(e):
        return rbf(e) - phi0 - e @ grad0.T
    return Custom(fn, n_inputs=2, names=[f"rbf{i}c" for i in range(rbf.n_features)])


def critic_basis(name: str):
    """``(basis, W0)`` of a critic row: each starts at ``W(0) = [1, 1, 1]`` on the quadratic part."""
    if name == "quadratic":
        return model.critic_basis(), [1.0, 1.0, 1.0]
    if name == "poly4":
        basis = Polynomial(2, degree=4, min_degree=2).to(**F64)
        return basis, [1.0, 1.0, 1.0] + [0.0] * (basis.n_features - 3)
    if name == "quadratic+rbf":
        basis = model.critic_basis() + centred_rbf()
        return basis, [1.0, 1.0, 1.0] + [0.0] * (basis.n_features - 3)
    raise ValueError(f"--critic must be among {CRITICS}, got {name!r}")


def critic_row(name: str, settings: dict, callback=None) -> dict:
    """The critic of basis ``name`` learning with the exact regressor, judged by ``J(W_hat)``.

    ``callback``: the loop's (:class:`~torchadp.OnlineLoop`), every simulated second.
    """
    from . import na2014

    basis, W0 = critic_basis(name)
    s = {**na2014.scenario_settings("probing"), "scenario": "probing", "noise": 0.0,
         "T": settings["critic_T"], "seed": settings["seed"], "compile": "auto"}
    loop = na2014.build(s, excitation_watch=None)
    # the same loop with this critic basis in place of the quadratic one
    old = loop.controller
    critic = ta.Critic(basis, torch.tensor(model.B, **F64), model.Q, model.R, W0=W0)
    controller = ta.TrackingController(old.identifier, critic)
    # the scenario's projection on the quadratic part; the other weights free
    extra = [None] * (basis.n_features - 3)
    critic_law = ta.ParameterEstimationError(
        [critic.W_hat], gain=s["gamma2"], ell=s["ell"],
        lower=na2014._bound(s["critic_lower"] + extra, -math.inf),
        upper=na2014._bound(s["critic_upper"] + extra, math.inf))
    loop = ta.OnlineLoop(model.dynamics, controller, loop.identifier_law, critic_law,
                         s["x0"], s["T"], s["dt"], model.reference, probing=loop.probing,
                         critic_gate=s["critic_gate"], excitation_watch=None, record_every=10,
                         compile="auto", callback=callback)
    start = time.perf_counter()
    row = {"critic": name, "features": basis.n_features, "diverged_at_s": None}
    try:
        tr = loop.run()
    except ta.Divergence as err:  # a finding of the row, not a failure of the table
        row.update(diverged_at_s=err.time, W_hat=None, moved=None, J_W_hat=None,
                   critic_regret=None, wall_s=time.perf_counter() - start)
        return row
    W = tr.W_hat[-1]
    J, ok = model.policy_cost(W, basis=None if name == "quadratic" else basis)
    J = J[0].item()
    row.update(W_hat=W[0].tolist(), moved=(W[0] - torch.tensor(W0, **F64)).abs().max().item(),
               J_W_hat=J if bool(ok[0]) else None,
               critic_regret=(J - model.J_BEST) / model.J_BEST if bool(ok[0]) else None,
               wall_s=time.perf_counter() - start)
    return row


def _fmt(v, spec=".3g"):
    return "-" if v is None else format(v, spec)


def table(rows, critic_rows) -> str:
    lines = [f"{'basis':<9} {'features':>8} {'heldout_rel_err':>15} {'e_rms_last_5s':>13} "
             f"{'cost':>8} {'lambda_min_P1':>13} {'(rel)':>9} {'excited':>7} {'wall_s':>7}"]
    for r in rows:
        lines.append(f"{r['basis']:<9} {r['features']:>8} {r['heldout_rel_err']:>15.4f} "
                     f"{r['e_rms_last_5s']:>13.4f} {r['cost']:>8.3f} "
                     f"{r['lambda_min_P1']:>13.2e} {r['lambda_min_P1_rel']:>9.1e} "
                     f"{r['excited_directions']:>7} {r['wall_s']:>7.1f}")
    if critic_rows:
        lines += ["", f"{'critic':<14} {'features':>8} {'J(W_hat)':>9} {'regret':>8} "
                      f"{'moved':>7}   (J(W_best), quadratic basis: {model.J_BEST:.4f})"]
        for r in critic_rows:
            if r["diverged_at_s"] is not None:
                lines.append(f"{r['critic']:<14} {r['features']:>8}   diverged at "
                             f"{r['diverged_at_s']:.3f} s")
                continue
            lines.append(f"{r['critic']:<14} {r['features']:>8} {_fmt(r['J_W_hat'], '.4f'):>9} "
                         f"{_fmt(r['critic_regret'], '.3f'):>8} {r['moved']:>7.3f}")
    return "\n".join(lines)


def figure(rows, out: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    labels = [f"{r['basis']} {r['features']}" for r in rows]
    for ax, key, title, line in ((axes[0], "heldout_rel_err", "held-out relative derivative "
                                  "error", 0.05),
                                 (axes[1], "e_rms_last_5s", "tracking error, rms over the "
                                  "last 5 s", 0.05)):
        ax.bar(range(len(rows)), [r[key] for r in rows])
        ax.axhline(line, color="k", ls=":", lw=0.8)
        ax.set_yscale("log")
        ax.set_xticks(range(len(rows)), labels, rotation=60, ha="right")
        ax.set_title(f"{title} (dotted: 0.05)")
    for family in FAMILIES[1:]:
        pts = [(r["features"], r["excited_directions"]) for r in rows if r["basis"] == family]
        if pts:
            axes[2].plot(*zip(*pts), "o-", label=family)
    top = max(r["features"] for r in rows)
    axes[2].plot([0, top], [0, top], "k:", lw=0.8, label="all features")
    axes[2].set(title=f"excited directions of P1 (eigenvalues > {EXCITED:g} of the largest)",
                xlabel="features")
    axes[2].legend()
    return save_figure(fig, out / "generic_bases.png", dpi=100)


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.basis is None and args.features is not None:
        parser.error("--features needs --basis")
    if args.basis is not None and args.features is None and args.basis != "exact":
        parser.error(f"--basis {args.basis} needs --features")
    try:
        settings = _settings(args.T, args.ell, args.heldout_T, args.seed)
    except ValueError as err:
        parser.error(str(err))
    rows_wanted = (TABLE if args.basis is None else
                   ((args.basis, args.features if args.features is not None else 3),))
    critics = (list(CRITICS) if args.basis is None else []) if args.critic is None else args.critic
    for family, features in rows_wanted:  # refuse a bad size before anything runs
        try:
            regressor(family, features, args.seed)
        except ValueError as err:
            parser.error(str(err))
    out = Path(args.out)
    before = set(out.rglob("*")) if out.exists() else None
    rows, critic_rows = [], []
    try:
        out.mkdir(parents=True, exist_ok=True)
        for family, features in rows_wanted:
            logger = ta.TensorBoardLogger(out / "tb" / f"{family}-{features}")
            try:
                rows.append(identifier_row(family, features, settings, logger))
            finally:
                logger.finalize()
            print(f"{family} {features}: held-out {rows[-1]['heldout_rel_err']:.4f}, "
                  f"e_rms_last_5s {rows[-1]['e_rms_last_5s']:.4f}", flush=True)
        for name in critics:
            critic_rows.append(critic_row(name, settings))
            r = critic_rows[-1]
            print(f"critic {name}: " + (f"diverged at {r['diverged_at_s']:.3f} s"
                                        if r["diverged_at_s"] is not None
                                        else f"regret {_fmt(r['critic_regret'], '.3f')}"),
                  flush=True)
    except KeyboardInterrupt:
        remove_new(out, before)
        raise
    summary = {"settings": settings, "rows": rows, "critic_rows": critic_rows}
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    print(table(rows, critic_rows))
    written = "" if args.no_figures else optional_figure(figure, rows, out)
    print(f"wrote {out / 'summary.json'}, {out / 'tb'}{written}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
