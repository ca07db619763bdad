"""Identifier and critic learning together on linear plants of n = 2 to 32 states.

    python -m experiments.scaling --out runs/scaling            # n = 2, 4, 8, 16, 32
    python -m experiments.scaling --n 3 --T 60 --out runs/n3

Each row is a seeded plant of ``models.linear`` (``A = -I + 0.3 N``,
``B = I + 0.2 N``, ``C^T = 0.5 N``, ``m = n``), tracking a sinusoidal
reference with a sum-of-sinusoids probing signal on every input
(``max(4, n)`` frequencies of amplitude ``--probe`` each, random phases, faded
out over 5 s at ``0.75 T``, so the last 5 s show the tracking without it);
``max(4, n)`` frequencies make the error span ``2n`` functions, whose
products can excite all ``l = n(n+1)/2`` quadratic monomials of the critic
(from n = 16 on, only weakly within a minute: see docs/results.md).
``Gamma1 = 500``, ``Gamma2 = 1e3``, ``ell = 1``, ``k = 1e-3``; ``C_hat(0) = 0``, ``W_hat(0)`` the weights of ``e^T e`` (admissible:
``ue = -B^T e``). The identifier learns from t = 0; the critic once the
identifier's online error bound (Remark 3) is below ``critic_gate = 1e-3``
(learning through the model while it is still far off diverged at n = 8).
The truths are exact: ``C``, and ``W*`` from the Riccati equation of
``(A + C^T, B, Q, R)``. Reports per row the relative errors, the simulated
times to reach 1e-2 in each (for good), the tracking error over the last 5 s,
and the cost: wall time per simulated second and steps per second (both
without the first compiled chunk, which holds the compile; ``compile_s``
is that chunk), and the process's peak resident memory so far.
``OUT/summary.json`` (``rows``), a table on stdout,
``OUT/cost_per_step.png`` (log-log against ``l``) and TensorBoard runs side
by side under ``OUT/tb/n<n>``. With no ``--n``, the table also has a
4-state converse-HJB row (``models.converse_hjb``, regulated to zero).
"""

from __future__ import annotations

import argparse
import json
import math
import resource
import sys
import time
from pathlib import Path

import numpy as np
import torch

import torchadp as ta
from models import converse_hjb, linear
from torchadp import metrics
from torchadp.improvement import ModelPolicyImprovement

from . import _trial
from ._cli import COMPILE, Parser, number_or_none, optional_figure, remove_new, save_figure

DEFAULTS = dict(T=60.0, dt=1e-3, k=1e-3, ell=1.0, gamma1=500.0, gamma2=1e3, seed=0, batch=1,
                probe=1.0, probe_until=0.75, w0_scale=1.0, record_dt=0.1, krylov_dim="auto",
                critic_gate=1e-3, off_trajectory=0, off_spread=1.0, critic="law", compile="auto")
SIZES = (2, 4, 8, 16, 32)
ROW_KEYS = ("plant", "n", "l", "c_rel_err", "w_rel_err", "regret", "e_rms_last_5s", "t_c_1e_2_s",
            "t_w_1e_2_s", "t_regret_1e_2_s", "wall_per_sim_s", "steps_per_s", "peak_mem_mb")


def _krylov(text):
    return text if text == "auto" else None if text.lower() == "none" else int(text)


def build_parser() -> argparse.ArgumentParser:
    p = Parser(prog="python -m experiments.scaling", description=__doc__.split("\n")[0],
               formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--n", type=int, nargs="+", default=None,
                   help=f"state dimensions (default: the table, {' '.join(map(str, SIZES))})")
    p.add_argument("--converse-n", type=int, nargs="*", default=None,
                   help="sizes of converse-HJB rows (default: 4 with the table, none with --n)")
    _run_flags(p)
    p.add_argument("--out", default="runs/scaling", help="output directory")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figure")
    return p


def trial_parser() -> argparse.ArgumentParser:
    """A trial's parameters (:mod:`experiments._trial`): one row, its plant and size."""
    p = Parser(prog="experiments.scaling trial")
    p.add_argument("--plant", choices=PLANTS, default="linear", help="the row's plant")
    p.add_argument("--n", type=int, default=4, help="its state dimension")
    return _run_flags(p)


def _run_flags(p):
    """The flags of a row's run, the command's and a trial's."""
    d = DEFAULTS
    p.add_argument("--T", type=float, default=d["T"], help="horizon in s")
    p.add_argument("--dt", type=float, default=d["dt"], help="sample step in s")
    p.add_argument("--gamma1", type=float, default=d["gamma1"], help="identifier gain (7)")
    p.add_argument("--gamma2", type=float, default=d["gamma2"], help="critic gain (38)")
    p.add_argument("--ell", type=float, default=d["ell"], help="forgetting rate of (5), (34)")
    p.add_argument("--critic-gate", type=number_or_none, default=d["critic_gate"],
                   help="identifier error bound below which the critic learns; 'none': "
                        "always")
    p.add_argument("--critic", choices=("law", "improvement"), default=d["critic"],
                   help="the critic law (38), or policy improvement through the identified "
                        "model (torchadp.improvement) in its place")
    p.add_argument("--off-trajectory", type=int, default=d["off_trajectory"], metavar="N",
                   help="the critic law's HJB samples a step off the trajectory "
                        "(ta.OffTrajectorySamples; 0: none)")
    p.add_argument("--off-spread", type=float, default=d["off_spread"],
                   help="their size relative to the largest error seen")
    p.add_argument("--probe", type=float, default=d["probe"],
                   help="probing amplitude of each sinusoid (max(4, n) per input)")
    p.add_argument("--seed", type=int, default=d["seed"], help="plant and probing seed")
    p.add_argument("--batch", type=int, default=d["batch"],
                   help="independent runs (probing phases) per plant")
    p.add_argument("--krylov-dim", type=_krylov, default=d["krylov_dim"],
                   help="Krylov space of the critic law's step (ParameterEstimationError); "
                        "'auto': dense up to 160 features, 'none': always dense")
    p.add_argument("--compile", choices=sorted(COMPILE), default=d["compile"],
                   help="run the loop in compiled chunks: 'auto' for runs of 10,000 steps or "
                        "more with at most 16 features, 'on' at any size (n = 32: a package "
                        "built in a minute or two, then about 3 times the eager loop's speed "
                        "while the critic learns), 'off'")
    return p


PLANTS = ("linear", "converse-hjb")


def _zero_reference(n):
    def reference(t):
        z = torch.zeros(len(t), n, dtype=torch.float64)
        return z, z.clone()
    return reference


def build(n: int, settings: dict, logger: ta.Logger | None = None, plant_kind="linear",
          **options) -> tuple:
    """``(loop, plant)`` for the row of size ``n`` of ``plant_kind`` (one of :data:`PLANTS`).

    ``options`` go to :class:`~torchadp.OnlineLoop` (e.g. ``callback``).

    ``'converse-hjb'``: the nonlinear plant of ``models.converse_hjb`` with its
    input gain ``g(x)``, regulated to zero (its truth is a regulator's).
    """
    f64 = {"dtype": torch.float64}
    if plant_kind == "linear":
        plant = linear.seeded(n, seed=settings["seed"])
        B, reference = torch.tensor(plant.B, **f64), linear.sinusoidal_reference(n)
    elif plant_kind == "converse-hjb":
        plant = converse_hjb.seeded(n, seed=settings["seed"])
        B, reference = plant.input_gain(), _zero_reference(n)
    else:
        raise ValueError(f"plant_kind must be one of {PLANTS}, got {plant_kind!r}")
    batch = settings["batch"]
    ident = ta.Identifier(torch.tensor(plant.A, **f64), B, plant.regressor(),
                          k=settings["k"], batch_size=batch)
    W0 = linear.quadratic_weights(settings["w0_scale"] * np.eye(n))
    critic = ta.Critic(plant.critic_basis(), B, torch.tensor(plant.Q, **f64), plant.R,
                       W0=W0, batch_size=batch)
    controller = ta.TrackingController(ident, critic)
    id_law = ta.ParameterEstimationError([ident.C_hat], gain=settings["gamma1"],
                                         ell=settings["ell"])
    off = settings.get("off_trajectory", 0)
    critic_law = improvement = None
    if settings.get("critic", "law") == "law":
        critic_law = ta.ParameterEstimationError(
            [critic.W_hat], gain=settings["gamma2"], ell=settings["ell"],
            krylov_dim=settings["krylov_dim"],
            off_trajectory=ta.OffTrajectorySamples(off, settings["off_spread"]) if off else None)
    else:
        improvement = ModelPolicyImprovement()
    frequencies = max(4, n)
    probe = ta.SumOfSinusoids(settings["probe"] * frequencies, (batch, plant.m),
                              n_frequencies=frequencies, seed=settings["seed"] + 1,
                              until=settings["probe_until"] * settings["T"],
                              fade_time=min(5.0, settings["probe_until"] * settings["T"]), **f64)
    record_every = max(1, round(settings["record_dt"] / settings["dt"]))
    compile = options.pop("compile", COMPILE[settings.get("compile", "auto")])
    loop = ta.OnlineLoop(plant.dynamics(), controller, id_law, critic_law,
                         torch.zeros(n, **f64), settings["T"], settings["dt"], reference,
                         probing=probe, logger=logger, record_every=record_every,
                         log_every=record_every,
                         truth={"C": plant.C, "W": plant.critic_weights()},
                         excitation_watch=None, compile=compile,
                         critic_gate=settings["critic_gate"] if critic_law else None,
                         policy_improvement=improvement, **options)
    return loop, plant


def row(n: int, settings: dict, logger: ta.Logger | None = None, plant_kind="linear",
        callback=None) -> dict:
    """Run the plant of size ``n`` and return its figures (lists per run where ``batch > 1``).

    ``logger`` receives, per recorded sample of run 0, the relative errors
    (``error/c_rel``, ``error/w_rel``), ``tracking/e_norm`` and ``time_s``,
    and the row's figures as HParams: one chart per figure with a line per
    row, where the loop's own per-entry charts would be 1,552 at n = 32.
    """
    loop, plant = build(n, settings, None, plant_kind, callback=callback)
    start = time.perf_counter()
    diverged = None
    try:
        tr = loop.run()
    except ta.Divergence as err:  # a result too: the row shows how far it got
        tr, diverged = err.trajectory, {"time": err.time, "message": str(err)}
        tr.steps, tr.extra = err.step, {**tr.extra, **loop.rec.extra}
    wall = time.perf_counter() - start
    first = tr.extra["first_step_s"]  # the first chunk (or step): where a compile happens
    done = loop._chunk_steps or 1
    steady_steps_per_s = (tr.steps - done) / max(wall - first, 1e-12)
    c_err = metrics.relative_error(tr.C_hat, plant.C)
    w_err = metrics.relative_error(tr.W_hat, plant.critic_weights())
    # the cost of the critic's policy against the Riccati one's (linear plants)
    regret = torch.tensor([[plant.policy_regret(w) if plant_kind == "linear" else math.nan
                            for w in rows.tolist()] for rows in tr.W_hat], dtype=torch.float64)

    if logger is not None:
        e_norm = tr.e[:, 0].norm(dim=-1)
        for k in range(len(tr.t)):
            logger.log_metrics({"error/c_rel": float(c_err[k, 0]),
                                "error/w_rel": float(w_err[k, 0]),
                                "tracking/e_norm": float(e_norm[k]), "time_s": float(tr.t[k])},
                               k * loop.record_every)

    def per_run(values):
        values = [None if v is None or not math.isfinite(v) else v for v in values]
        return values[0] if len(values) == 1 else values

    result = {
        "plant": plant_kind, "n": n, "l": n * (n + 1) // 2,
        "c_rel_err": per_run(c_err[-1].tolist()),
        "w_rel_err": per_run(w_err[-1].tolist()),
        "regret": per_run(regret[-1].tolist()),
        "t_regret_1e_2_s": per_run(metrics.settling_time(tr.t, regret.abs(), 1e-2))
        if plant_kind == "linear" else None,
        "e_rms_last_5s": per_run(metrics.rms_last(tr.t, tr.e, 5.0).tolist()),
        "t_c_1e_2_s": per_run(metrics.settling_time(tr.t, c_err, 1e-2)),
        "t_w_1e_2_s": per_run(metrics.settling_time(tr.t, w_err, 1e-2)),
        "wall_per_sim_s": 1.0 / (settings["dt"] * steady_steps_per_s),
        "steps_per_s": steady_steps_per_s,
        "compile_s": first if loop._chunk is not None else 0.0,
        "peak_mem_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "compiled": loop._chunk is not None,
        "diverged": diverged,
    }
    if logger is not None:
        logger.log_hyperparams({"plant": plant_kind, "n": n, **{k: v for k, v in settings.items()
                                                               if k != "krylov_dim"}},
                               {f"final/{k}": float(result[k]) for k in ("c_rel_err", "w_rel_err")
                                if isinstance(result[k], float)})
    return result


def _fmt(value):
    if value is None:
        return "never"
    if isinstance(value, list):
        finite = [v for v in value if v is not None]
        return f"{np.median(finite):.3g} (worst {max(finite):.3g})" if finite else "never"
    return f"{value:.3g}" if isinstance(value, float) else str(value)


def table(rows: list[dict]) -> str:
    lines = ["  ".join(f"{k:>14}" for k in ROW_KEYS)]
    for r in rows:
        lines.append("  ".join(f"{_fmt(r[k]):>14}" for k in ROW_KEYS))
        if r.get("diverged"):
            lines.append(f"{'':>14}  diverged at t = {r['diverged']['time']:.2f} s: the figures "
                         f"above are of the run up to then")
    return "\n".join(lines)


def figure(rows: list[dict], out: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for kind, style in (("linear", "o-"), ("converse-hjb", "s")):
        mine = [r for r in rows if r["plant"] == kind]
        if not mine:
            continue
        ls, us = [r["l"] for r in mine], [1e6 / r["steps_per_s"] for r in mine]
        ax.loglog(ls, us, style, label=kind)
        for r, x, y in zip(mine, ls, us):
            ax.annotate(f"n = {r['n']}{' (compiled)' if r['compiled'] else ''}", (x, y),
                        textcoords="offset points", xytext=(4, -10), fontsize=8)
    ax.legend(fontsize=8)
    ax.set(xlabel="critic features l = n(n+1)/2", ylabel="wall time per step [us]",
           title="cost per step, B = 1, float64, CPU")
    ax.grid(True, which="both", lw=0.3)
    return save_figure(fig, out / "cost_per_step.png", dpi=110)


def _settings(args) -> dict:
    return {**DEFAULTS, **{k: getattr(args, k) for k in (
        "T", "dt", "gamma1", "gamma2", "probe", "seed", "batch", "krylov_dim", "ell",
        "critic_gate", "off_trajectory", "off_spread", "critic", "compile")}}


def _check(settings, rows_to_run):
    """``ValueError`` for a setting or a row's size out of range."""
    for key in ("T", "dt", "gamma1", "gamma2", "ell", "critic_gate"):
        if settings[key] is not None:
            ta.positive_float("--" + key.replace("_", "-"), settings[key])
    for kind, n in rows_to_run:
        if n < (1 if kind == "linear" else 2):
            raise ValueError(f"--{'n' if kind == 'linear' else 'converse-n'} must be "
                             f"{'positive integers' if kind == 'linear' else 'integers >= 2'}"
                             f", got {n}")


def trial_settings(config: dict) -> tuple:
    """``((plant, n), settings)`` of a trial's ``config``; ``ValueError`` names a bad one."""
    args = _trial.parse(trial_parser(), config)
    settings = _settings(args)
    _check(settings, [(args.plant, args.n)])
    return (args.plant, args.n), settings


#: the figures a trial reports as it goes, then ends with (with those of :func:`row`)
PROGRESS_KEYS = ("c_rel_err", "w_rel_err")


def trial(config: dict, report, log_dir=None) -> dict:
    """One row of ``config`` as a trial of a sweep: :func:`row`'s figures (per-run lists as
    their mean and ``<key>_worst``), with ``diverged``, ``diverged_at_s`` and ``time_s``.

    Reports ``time_s`` and :data:`PROGRESS_KEYS` every simulated second.
    """
    (plant_kind, n), settings = trial_settings(config)

    def progress(loop):
        if loop.step < loop.N:
            C, W, truth = (loop.controller.identifier.C_hat, loop.controller.critic.W_hat,
                           loop.truth)
            figures = {"c_rel_err": metrics.relative_error(C[None], truth["C"])[0].tolist(),
                       "w_rel_err": metrics.relative_error(W[None], truth["W"])[0].tolist()}
            report({"time_s": loop.time, **_trial.scalars(figures, PROGRESS_KEYS)})

    logger = None if log_dir is None else ta.TensorBoardLogger(log_dir)
    try:
        figures = row(n, settings, logger, plant_kind, callback=progress)
    finally:
        if logger is not None:
            logger.finalize()
    diverged = figures.pop("diverged")
    lists = [k for k, v in figures.items() if isinstance(v, list)]
    return {**figures, **_trial.scalars(figures, lists), "diverged": diverged is not None,
            "diverged_at_s": None if diverged is None else diverged["time"],
            "time_s": settings["T"] if diverged is None else diverged["time"]}


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    settings = _settings(args)
    rows_to_run = [("linear", n) for n in (args.n or SIZES)]
    converse = args.converse_n if args.converse_n is not None else ([] if args.n else [4])
    rows_to_run += [("converse-hjb", n) for n in converse]
    out = Path(args.out)
    before = set(out.rglob("*")) if out.exists() else None
    rows = []
    try:
        _check(settings, rows_to_run)
        out.mkdir(parents=True, exist_ok=True)
        for kind, n in rows_to_run:
            name = f"n{n}" if kind == "linear" else f"converse-n{n}"
            logger = ta.TensorBoardLogger(out / "tb" / name)
            try:
                rows.append(row(n, settings, logger, kind))
            finally:
                logger.finalize()
            print("\n".join(table(rows[-1:]).splitlines()[0 if len(rows) == 1 else 1:]),
                  flush=True)
    except ValueError as err:
        remove_new(out, before)
        sys.stderr.write(f"{parser.prog}: error: {err}\n")
        return 2
    (out / "summary.json").write_text(json.dumps({"settings": settings, "rows": rows}, indent=2))
    written = "" if args.no_figures else optional_figure(figure, rows, out)
    print(f"wrote {out / 'summary.json'}, {out / 'tb'}{written}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
