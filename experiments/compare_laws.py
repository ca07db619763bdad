"""The parameter-estimation-error laws against the baselines the paper claims to beat.

    python -m experiments.compare_laws --out runs/compare          # all three benchmarks
    python -m experiments.compare_laws --benchmark vl2010 --out runs/compare-vl

Three laws, each a pair (identifier law, critic law) of ``torchadp.optim``:

* ``pee``: the paper's parameter-estimation-error law (7) and (38) for both;
* ``gradient``: the observer-based gradient identifier (``ObserverGradient``,
  observer gain ``K = 10``) and the normalised gradient critic of
  Vamvoudakis and Lewis (2010) (``NormalisedGradient``);
* ``rls``: normalised recursive least squares with bounded-gain forgetting
  (``RecursiveLeastSquares``, ``beta0 = 1``, ``tr Gamma <= 10 p gamma0``) for
  both, as in Bhasin et al. (2013).

Three benchmarks, each with a truth:

* ``vl2010``: the exact example of Vamvoudakis and Lewis (``models.vl2010``,
  ``W* = [0.5, 0, 1]``), known dynamics, the critic alone, their probing
  signal; the seeds draw ``x(0)`` from ``[0.5, 1.5]^2`` (run 0: ``[1, 1]``);
  40 s;
* ``linear``: a seeded 3-state linear plant (``models.linear.seeded(3)``)
  against ``C`` and the Riccati weights, identifier and critic together, a
  sinusoidal reference, 4 sinusoids of amplitude 0.5 on each input (phases
  from the seed, faded out from ``0.75 T``); 30 s;
* ``na2014``: the paper's plant (42), identifier and critic together,
  clean measurements and the probing scenario's signal (amplitude 0.5, 8
  sinusoids, phases from the seed, until 15 s); the critic is judged by the
  regret of its policy's cost, ``(J(W_hat) - J(W_best)) / J(W_best)``
  (``models.na2014.policy_cost``), and its distance to ``W_best``; 20 s.

Every law runs on the same plant, excitation and seeds, with no critic gate
(the gate is the PEE law's own error bound: it would favour one law), from
the same initial estimates (``C_hat(0) = 0``; ``W_hat(0)`` the benchmark's
admissible start), ``dt = 1e-3``, float64. **The sweep.** Each law's gains
are swept over five to seven log-spaced values each (:data:`SWEEPS`), every pair of
identifier and critic gains over all ``--batch`` seeds, in one batched loop
per law and benchmark (per-run gains). A gain pair with a diverged run is not
chosen while another has none. Of the others, the identifier's gain is the
one with the smallest median time to 1% (for good) over its runs, the
critic's, among the pairs with that identifier gain, the one with the
smallest median time to 1% of ``W*`` (on ``na2014``: the smallest median
regret); ties go to the smaller median final error. The figures are those of the chosen pair's ``--batch``
runs: median and worst of the times to 5% and 1% (None where a run never gets
there for good: the worst is then None), final errors, the tracking cost
``int e^T Q e + u^T R u dt``, and the count of diverged (masked) runs.

Writes ``OUT/summary.json`` (``laws``: each law's figures per benchmark, and
the whole sweep), a table on stdout, ``OUT/error_curves.png`` (median
relative error against time, per law, identifier and critic, per benchmark)
and TensorBoard runs side by side under ``OUT/tb/<benchmark>/<law>`` (the
median curves of the chosen gains).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import torch

import torchadp as ta
from models import linear, na2014, vl2010
from torchadp import metrics

from . import na2014 as na2014_experiment
from . import _trial
from ._cli import Parser, optional_figure, remove_new, save_figure

BENCHMARKS = ("vl2010", "linear", "na2014")
LAWS = ("pee", "gradient", "rls")
#: identifier and critic gains swept per law: log-spaced, wide enough that each law's best
#: lies inside on some benchmark (the paper's plant wants a critic gain near 0.2, the exact
#: benchmarks a large one)
SWEEPS = {
    "pee": {"identifier": (30.0, 100.0, 300.0, 1000.0, 3000.0),
            "critic": (0.1, 1.0, 10.0, 100.0, 1000.0, 10000.0, 100000.0)},
    "gradient": {"identifier": (1.0, 10.0, 100.0, 1000.0, 10000.0),
                 "critic": (0.1, 1.0, 5.0, 20.0, 100.0, 500.0)},
    "rls": {"identifier": (0.1, 1.0, 10.0, 100.0, 1000.0),
            "critic": (0.01, 0.1, 1.0, 10.0, 100.0, 1000.0, 10000.0)},
}
HORIZON = {"vl2010": 40.0, "linear": 30.0, "na2014": 20.0}
DEFAULTS = dict(batch=32, seed=0, dt=1e-3, k=1e-3, ell=1.0, observer_gain=10.0, T=None)


def build_parser() -> argparse.ArgumentParser:
    p = Parser(prog="python -m experiments.compare_laws", description=__doc__.split("\n")[0],
               formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--benchmark", nargs="+", choices=BENCHMARKS, default=list(BENCHMARKS),
                   help="benchmarks to run")
    p.add_argument("--laws", nargs="+", choices=LAWS, default=list(LAWS), help="laws to compare")
    p.add_argument("--batch", type=int, default=DEFAULTS["batch"],
                   help="seeds (runs) per gain pair, the same for every law")
    p.add_argument("--T", type=float, default=None,
                   help="horizon in s (default per benchmark: "
                        + ", ".join(f"{k} {v:g}" for k, v in HORIZON.items()) + ")")
    p.add_argument("--seed", type=int, default=DEFAULTS["seed"], help="first seed")
    p.add_argument("--out", default="runs/compare", help="output directory")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figure")
    return p


class Tiled:
    """A signal of ``S`` runs repeated ``G`` times along the batch: every gain sees the same seeds."""

    def __init__(self, signal, repeats):
        self.signal, self.repeats = signal, repeats

    def __call__(self, t):
        return self.signal(t).repeat(self.repeats, 1)

    def on_grid(self, t):
        return self.signal.on_grid(t).repeat(1, self.repeats, 1)


def _laws(law, ident, critic, g1, g2, settings):
    """The pair of laws ``law`` on ``ident.C_hat`` and ``critic.W_hat`` (gains per run)."""
    ell = settings["ell"]
    if law == "pee":
        make_id = lambda: ta.ParameterEstimationError([ident.C_hat], gain=g1, ell=ell)  # noqa: E731
        make_cr = lambda: ta.ParameterEstimationError([critic.W_hat], gain=g2, ell=ell)  # noqa: E731
    elif law == "gradient":
        make_id = lambda: ta.ObserverGradient([ident.C_hat], gain=g1, A=ident.A,  # noqa: E731
                                              observer_gain=settings["observer_gain"])
        make_cr = lambda: ta.NormalisedGradient([critic.W_hat], gain=g2)  # noqa: E731
    else:
        make_id = lambda: ta.RecursiveLeastSquares([ident.C_hat], gain=g1)  # noqa: E731
        make_cr = lambda: ta.RecursiveLeastSquares([critic.W_hat], gain=g2)  # noqa: E731
    return (None if g1 is None else make_id()), make_cr()


def grid(law: str, benchmark: str, batch: int):
    """``(g1 (R,) or None, g2 (R,))``: the gain pairs of the sweep, each repeated over the seeds.

    Run ``r`` has seed ``r % batch``; ``vl2010`` sweeps the critic's gain alone.
    """
    sweep = SWEEPS[law]
    if benchmark == "vl2010":
        return None, np.repeat(sweep["critic"], batch)
    g1, g2 = np.meshgrid(sweep["identifier"], sweep["critic"], indexing="ij")
    return np.repeat(g1.ravel(), batch), np.repeat(g2.ravel(), batch)


def build(benchmark: str, law: str, settings: dict, T: float, gains=None, **options):
    """``(loop, truth)`` of one law's whole sweep on ``benchmark``.

    ``gains``: one pair ``(identifier, critic)`` (the identifier's None on
    ``vl2010``) over the ``batch`` seeds in place of the sweep's grid.

    ``truth`` holds ``C`` (or None), ``W`` (the critic's reference weights),
    the gains per run and what the cost needs. ``options`` override
    :class:`~torchadp.OnlineLoop` arguments (e.g. ``compile=True``).
    """
    f64 = {"dtype": torch.float64}
    S, seed = settings["batch"], settings["seed"]
    if gains is None:
        g1, g2 = grid(law, benchmark, S)
    else:
        g1 = None if benchmark == "vl2010" else np.repeat([float(gains[0])], S)
        g2 = np.repeat([float(gains[1])], S)
    R = len(g2)
    G = R // S
    gen = torch.Generator().manual_seed(seed)
    if benchmark == "vl2010":
        ident = ta.Identifier(torch.tensor(vl2010.A, **f64), vl2010.input_gain,
                              vl2010.regressor(), k=settings["k"], C0=vl2010.C_TRUE,
                              batch_size=R)
        critic = ta.Critic(vl2010.critic_basis(), vl2010.input_gain,
                           torch.tensor(vl2010.Q, **f64), vl2010.R, W0=vl2010.W0, batch_size=R)
        x0 = torch.tensor(vl2010.X0, **f64) + torch.rand(S, 2, generator=gen, **f64) - 0.5
        x0[0] = torch.tensor(vl2010.X0, **f64)
        probe = ta.VamvoudakisLewisProbe((R, 1), **f64)
        plant, reference = vl2010.dynamics, vl2010.reference
        truth = {"C": None, "W": torch.tensor(vl2010.W_STAR, **f64), "Q": vl2010.Q, "R": vl2010.R}
    elif benchmark == "linear":
        lp = linear.seeded(3, seed=seed)
        B = torch.tensor(lp.B, **f64)
        ident = ta.Identifier(torch.tensor(lp.A, **f64), B, lp.regressor(), k=settings["k"],
                              batch_size=R)
        critic = ta.Critic(lp.critic_basis(), B, torch.tensor(lp.Q, **f64), lp.R,
                           W0=linear.quadratic_weights(np.eye(3)), batch_size=R)
        x0 = torch.zeros(S, 3, **f64)
        probe = Tiled(ta.SumOfSinusoids(2.0, (S, 3), n_frequencies=4, seed=seed + 1,
                                        until=0.75 * T, fade_time=min(5.0, 0.75 * T), **f64), G)
        plant, reference = lp.dynamics(), linear.sinusoidal_reference(3)
        truth = {"C": torch.tensor(lp.C, **f64), "W": lp.critic_weights(), "Q": lp.Q, "R": lp.R}
    elif benchmark == "na2014":
        A, B = torch.tensor(na2014.A, **f64), torch.tensor(na2014.B, **f64)
        ident = ta.Identifier(A, B, na2014.regressor(), k=settings["k"], batch_size=R)
        critic = ta.Critic(na2014.critic_basis(), B, na2014.Q, na2014.R, W0=[1.0, 1.0, 1.0],
                           batch_size=R)
        x0 = torch.zeros(S, 2, **f64)
        until = min(15.0, T)
        probe = Tiled(ta.SumOfSinusoids(0.5, (S, 1), n_frequencies=8, seed=seed, until=until,
                                        fade_time=min(1.0, until), **f64), G)
        plant, reference = na2014.dynamics, na2014.reference
        truth = {"C": torch.tensor(na2014.C_TRUE, **f64),
                 "W": torch.tensor(na2014.W_BEST, **f64), "Q": na2014.Q, "R": na2014.R}
    else:
        raise ValueError(f"--benchmark must be one of {BENCHMARKS}, got {benchmark!r}")
    id_law, critic_law = _laws(law, ident, critic, None if g1 is None else list(g1), list(g2),
                               settings)
    record_every = max(1, round(0.02 / settings["dt"]))
    loop_options = dict(probing=probe, record_every=record_every, excitation_watch=None,
                        compile="auto", guard=ta.FaultGuard(1e4, 1e4, on_fault="mask"))
    loop_options.update(options)
    loop = ta.OnlineLoop(plant, ta.TrackingController(ident, critic), id_law, critic_law,
                         x0.repeat(G, 1), T, settings["dt"], reference, **loop_options)
    truth.update(g1=g1, g2=g2, seeds=S)
    return loop, truth


def _key(values):
    """The median of per-run figures, a None (never) counted as inf: how gains are ranked."""
    return float(np.median([math.inf if v is None else v for v in values]))


def _median_worst(values, worst=max):
    """``(median, worst)`` of per-run figures; a None (never) makes the worst None."""
    finite = [v for v in values if v is not None]
    if not finite:
        return None, None
    median = _key(values)
    return (None if math.isinf(median) else median), (
        None if len(finite) < len(values) else float(worst(finite)))


def _times(t, err, alive):
    """Settling times to 5% and 1%, per run (None where never, or for a diverged run)."""
    out = {}
    for key, level in (("t_5pct_s", 0.05), ("t_1pct_s", 0.01)):
        out[key] = [None if not a else v for v, a in
                    zip(metrics.settling_time(t, err, level), alive)]
    return out


def per_run(tr: ta.Trajectory, truth: dict, benchmark: str) -> dict:
    """The figures of every run of a sweep (lists over runs)."""
    R = tr.x.shape[1]
    alive = [b not in tr.extra.get("masked", {}) for b in range(R)]
    figures = {"alive": alive}
    if truth["C"] is not None:
        c_err = metrics.relative_error(tr.C_hat, truth["C"])
        figures["identifier"] = {**_times(tr.t, c_err, alive),
                                 "final": [e if a else None
                                           for e, a in zip(c_err[-1].tolist(), alive)]}
    w_err = metrics.relative_error(tr.W_hat, truth["W"])
    critic = {**_times(tr.t, w_err, alive),
              "final": [e if a else None for e, a in zip(w_err[-1].tolist(), alive)]}
    if benchmark == "na2014":
        regret = na2014_experiment.critic_cost(tr.W_hat[-1])["critic_regret"]
        critic["regret"] = [r if a else None for r, a in zip(regret, alive)]
        del critic["t_5pct_s"], critic["t_1pct_s"]  # the law's fixed point is not W_best
    figures["critic"] = critic
    e = tr.x - tr.xd
    cost = metrics.tracking_cost(tr.t, e, tr.u, truth["Q"], truth["R"])
    figures["cost"] = [c if a else None for c, a in zip(cost.tolist(), alive)]
    figures["c_err_curve"] = (None if truth["C"] is None else c_err)
    figures["w_err_curve"] = w_err
    return figures


def choose(figures: dict, truth: dict, benchmark: str) -> dict:
    """The chosen gains and the sweep table (see the module docstring).

    Only gain pairs none of whose runs diverged are candidates (all pairs when
    every one has a diverged run). The identifier's gain is the candidates'
    with the smallest median time to 1% over their runs (ties: median final
    error), the critic's the best of the candidates with that identifier gain.
    """
    S, g1, g2 = truth["seeds"], truth["g1"], truth["g2"]
    R = len(g2)
    alive = np.array(figures["alive"])
    pairs = [np.arange(start, start + S) for start in range(0, R, S)]
    candidates = [idx for idx in pairs if alive[idx].all()] or pairs
    best1 = None
    if g1 is not None:
        ident = figures["identifier"]
        options = []
        for g in sorted({float(g1[idx[0]]) for idx in candidates}):
            idx = np.concatenate([i for i in candidates if g1[i[0]] == g])
            options.append((_key([ident["t_1pct_s"][i] for i in idx]),
                            _key([ident["final"][i] for i in idx]), g))
        best1 = min(options)[2]
        candidates = [idx for idx in candidates if g1[idx[0]] == best1]
    critic = figures["critic"]
    primary = "regret" if benchmark == "na2014" else "t_1pct_s"
    best2, chosen = min(((_key([critic[primary][i] for i in idx]),
                          _key([critic["final"][i] for i in idx]), float(g2[idx[0]]), idx)
                         for idx in candidates), key=lambda o: o[:3])[2:]
    sweep = []
    for start in range(0, R, S):  # the sweep table: medians per gain pair
        idx = range(start, start + S)
        row = {"identifier_gain": None if g1 is None else float(g1[start]),
               "critic_gain": float(g2[start]), "diverged": int((~alive[start:start + S]).sum())}
        for part in ("identifier", "critic"):
            if part in figures:
                for key, values in figures[part].items():
                    row[f"{part}_{key}_median"] = _median_worst([values[i] for i in idx])[0]
        sweep.append(row)
    return {"identifier_gain": best1, "critic_gain": best2, "rows": chosen, "sweep": sweep}


def summarize(figures: dict, chosen: dict) -> dict:
    """Median and worst of each figure over the chosen gains' runs."""
    idx = chosen["rows"]
    out = {"identifier_gain": chosen["identifier_gain"], "critic_gain": chosen["critic_gain"],
           "diverged": int(sum(not figures["alive"][i] for i in idx)), "runs": len(idx)}
    for part in ("identifier", "critic"):
        if part not in figures:
            out[part] = None
            continue
        out[part] = {}
        for key, values in figures[part].items():
            median, worst = _median_worst([values[i] for i in idx])
            out[part][key] = {"median": median, "worst": worst}
    median, worst = _median_worst([figures["cost"][i] for i in idx])
    out["cost"] = {"median": median, "worst": worst}
    return out


def run_benchmark(benchmark, laws, settings, logger_root=None):
    """``{law: summary}`` and the median curves ``{law: (t, c_curve, w_curve)}``."""
    T = settings["T"] or HORIZON[benchmark]
    results, curves = {}, {}
    for law in laws:
        loop, truth = build(benchmark, law, settings, T)
        start = time.perf_counter()
        with warnings.catch_warnings():  # a diverged run is masked and counted in the table
            warnings.filterwarnings("ignore", message="masked: ", category=RuntimeWarning)
            tr = loop.run()
        wall = time.perf_counter() - start
        figures = per_run(tr, truth, benchmark)
        chosen = choose(figures, truth, benchmark)
        results[law] = {**summarize(figures, chosen), "sweep": chosen["sweep"],
                        "sweep_wall_s": wall, "sweep_runs": len(truth["g2"]), "T": T}
        idx = torch.as_tensor(chosen["rows"])
        c = figures["c_err_curve"]
        curves[law] = (tr.t, None if c is None else c[:, idx].median(1).values,
                       figures["w_err_curve"][:, idx].median(1).values)
        if logger_root is not None:
            _log(logger_root / benchmark / law, *curves[law])
    return results, curves


def _log(path, t, c, w):
    logger = ta.TensorBoardLogger(path)
    try:
        for i in range(0, len(t), 5):
            values = {"time_s": float(t[i]), "error/w_rel_median": float(w[i])}
            if c is not None:
                values["error/c_rel_median"] = float(c[i])
            logger.log_metrics(values, step=i)
    finally:
        logger.finalize()


def _fmt(value, unit=""):
    if value is None:
        return "never" if unit else "-"
    return f"{value:.3g}{unit}"


def table(summary: dict) -> str:
    """The head-to-head, one line per benchmark and law: median (worst) of each figure."""
    head = (f"{'benchmark':<8} {'law':<9} {'gains (id, critic)':<19} {'id t5%':>15} "
            f"{'id t1%':>15} {'id final':>17} {'critic t5%':>15} {'critic t1%':>15} "
            f"{'critic final':>17} {'regret':>17} {'cost':>15} div")
    lines = [head, "-" * len(head)]
    for benchmark, laws in summary["benchmarks"].items():
        for law, s in laws.items():
            def cell(part, key, unit=""):
                if s[part] is None or key not in s[part]:
                    return "-"
                v = s[part][key]
                return f"{_fmt(v['median'], unit)} ({_fmt(v['worst'], unit)})"
            gains = f"{_fmt(s['identifier_gain'])}, {_fmt(s['critic_gain'])}"
            lines.append(
                f"{benchmark:<8} {law:<9} {gains:<19} {cell('identifier', 't_5pct_s', ' s'):>15} "
                f"{cell('identifier', 't_1pct_s', ' s'):>15} {cell('identifier', 'final'):>17} "
                f"{cell('critic', 't_5pct_s', ' s'):>15} {cell('critic', 't_1pct_s', ' s'):>15} "
                f"{cell('critic', 'final'):>17} {cell('critic', 'regret'):>17} "
                f"{_fmt(s['cost']['median'])} ({_fmt(s['cost']['worst'])}) {s['diverged']:>3}")
    return "\n".join(lines)


def ratios(summary: dict) -> dict:
    """Median time to 1% of each baseline over the PEE law's, per benchmark and estimator."""
    out = {}
    for benchmark, laws in summary["benchmarks"].items():
        if "pee" not in laws:
            continue
        for part in ("identifier", "critic"):
            base = laws["pee"][part]
            if base is None or "t_1pct_s" not in base or base["t_1pct_s"]["median"] is None:
                continue
            for law, s in laws.items():
                if law == "pee" or s[part] is None:
                    continue
                t = s[part]["t_1pct_s"]["median"]
                out[f"{benchmark}/{part}/{law}_over_pee"] = (
                    None if t is None else t / base["t_1pct_s"]["median"])
    return out


def figure(curves: dict, out: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(curves), 2, figsize=(11, 3.2 * len(curves)), squeeze=False)
    for row, (benchmark, laws) in enumerate(curves.items()):
        for col, (name, k) in enumerate((("identifier: ||C_hat - C|| / ||C||", 1),
                                         ("critic: ||W_hat - W*|| / ||W*||", 2))):
            ax = axes[row, col]
            drawn = [(law, c) for law, c in laws.items() if c[k] is not None]
            if not drawn:  # the critic alone: no identifier curve
                ax.set_axis_off()
                ax.text(0.5, 0.5, f"{benchmark}: known dynamics, the critic alone",
                        ha="center", va="center", transform=ax.transAxes)
                continue
            for law, curve in drawn:
                ax.semilogy(curve[0], curve[k].clamp(min=1e-12), label=law)
            what = name if benchmark != "na2014" or k == 1 else name.replace("W*", "W_best")
            ax.set(title=f"{benchmark}, {what} (median)", xlabel="t [s]")
            ax.axhline(0.01, color="grey", lw=0.6, ls=":")
            ax.legend()
    return save_figure(fig, out / "error_curves.png", dpi=100)


def trial_parser() -> argparse.ArgumentParser:
    """A trial's parameters (:mod:`experiments._trial`): one law's gains on one benchmark."""
    p = Parser(prog="experiments.compare_laws trial")
    p.add_argument("--benchmark", choices=BENCHMARKS, default="na2014")
    p.add_argument("--law", choices=LAWS, default="pee")
    p.add_argument("--identifier-gain", type=float, default=None,
                   help="the identifier law's gain (none on vl2010)")
    p.add_argument("--critic-gain", type=float, default=None, help="the critic law's gain")
    p.add_argument("--batch", type=int, default=DEFAULTS["batch"], help="seeds (runs)")
    p.add_argument("--T", type=float, default=None, help="horizon in s (default per benchmark)")
    p.add_argument("--seed", type=int, default=DEFAULTS["seed"], help="first seed")
    return p


def trial_settings(config: dict) -> tuple:
    """``(benchmark, law, gains, T, settings)`` of a trial's ``config``.

    ``ValueError`` names a bad parameter or value.
    """
    args = _trial.parse(trial_parser(), config)
    if args.batch < 1:
        raise ValueError(f"batch must be a positive integer, got {args.batch}")
    if args.T is not None:
        ta.positive_float("T", args.T)
    needed = ("critic_gain",) if args.benchmark == "vl2010" else ("identifier_gain", "critic_gain")
    for name in needed:
        if getattr(args, name) is None:
            raise ValueError(f"{name} must be given (a gain > 0) on the {args.benchmark} benchmark")
        ta.positive_float(name, getattr(args, name))
    settings = {**DEFAULTS, "batch": args.batch, "seed": args.seed, "T": args.T}
    return (args.benchmark, args.law, (args.identifier_gain, args.critic_gain),
            args.T or HORIZON[args.benchmark], settings)


def _flat(tree, prefix=""):
    out = {}
    for key, value in tree.items():
        if isinstance(value, dict):
            out.update(_flat(value, f"{prefix}{key}_"))
        else:
            out[prefix + key] = value
    return out


def trial(config: dict, report, log_dir=None) -> dict:
    """One law's gain pair on one benchmark over ``batch`` seeds, as a trial of a sweep.

    Reports ``time_s`` and the median relative errors ``c_rel_err_median``
    (not on ``vl2010``), ``w_rel_err_median`` every simulated second; returns
    the figures of the module docstring flat (``identifier_t_1pct_s_median``,
    ``critic_final_worst``, ``cost_median``, ``diverged_runs``, ...; on
    ``na2014`` ``critic_regret_median``), with ``diverged`` (every run) and
    ``diverged_at_s``. With ``log_dir``, the median curves go there.
    """
    benchmark, law, gains, T, settings = trial_settings(config)

    def progress(loop):
        if loop.step < loop.N:
            now = {"time_s": loop.time}
            for key, estimate in (("c_rel_err_median", loop.controller.identifier.C_hat),
                                  ("w_rel_err_median", loop.controller.critic.W_hat)):
                part = "C" if key[0] == "c" else "W"
                if truth[part] is not None:
                    err = metrics.relative_error(estimate[None], truth[part])[0]
                    now[key] = float(err[loop.alive].median()) if loop.alive.any() else None
            report(now)

    loop, truth = build(benchmark, law, settings, T, gains=gains, callback=progress)
    with warnings.catch_warnings():  # a diverged run is masked and counted
        warnings.filterwarnings("ignore", message="masked: ", category=RuntimeWarning)
        try:
            tr = loop.run()
        except ta.Divergence as err:  # every run diverged
            return {"diverged": True, "diverged_at_s": err.time, "time_s": err.time,
                    "diverged_runs": settings["batch"], "wall_s": loop.wall_s}
    figures = per_run(tr, truth, benchmark)
    if log_dir is not None:
        idx = torch.arange(tr.x.shape[1])
        c = figures["c_err_curve"]
        _log(Path(log_dir), tr.t, None if c is None else c[:, idx].median(1).values,
             figures["w_err_curve"][:, idx].median(1).values)
    summary = summarize(figures, {"identifier_gain": gains[0], "critic_gain": gains[1],
                                  "rows": list(range(tr.x.shape[1]))})
    flat = _flat({k: v for k, v in summary.items() if k not in ("diverged", "runs")})
    return {**flat, "diverged_runs": summary["diverged"], "diverged": False,
            "diverged_at_s": None, "time_s": T, "wall_s": tr.wall_s}


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.batch < 1:
        parser.error(f"--batch must be a positive integer, got {args.batch}")
    if args.T is not None and not (math.isfinite(args.T) and args.T > 0):
        parser.error(f"--T must be a finite number > 0, got {args.T}")
    settings = {**DEFAULTS, "batch": args.batch, "seed": args.seed, "T": args.T}
    out = Path(args.out)
    before = set(out.rglob("*")) if out.exists() else None
    summary = {"settings": settings, "sweeps": SWEEPS, "benchmarks": {}, "laws": {}}
    curves = {}
    try:
        out.mkdir(parents=True, exist_ok=True)
        for benchmark in dict.fromkeys(args.benchmark):
            results, curves[benchmark] = run_benchmark(benchmark, list(dict.fromkeys(args.laws)),
                                                       settings, out / "tb")
            summary["benchmarks"][benchmark] = {
                law: {k: v for k, v in r.items() if k != "sweep"} for law, r in results.items()}
            for law, r in results.items():
                summary["laws"].setdefault(law, {})[benchmark] = r
            print(f"{benchmark}: done", flush=True)
    except (ValueError, KeyboardInterrupt) as err:
        remove_new(out, before)
        if isinstance(err, KeyboardInterrupt):
            raise
        sys.stderr.write(f"{parser.prog}: error: {err}\n")
        return 2
    summary["ratios_t_1pct"] = ratios(summary)
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    print(table(summary))
    print("median time to 1% (for good), baseline / PEE: " + ", ".join(
        f"{k} {_fmt(v)}" for k, v in summary["ratios_t_1pct"].items()))
    written = "" if args.no_figures else optional_figure(figure, curves, out)
    print(f"wrote {out / 'summary.json'}, {out / 'tb'}{written}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
