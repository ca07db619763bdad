"""The critic against an exact optimal value: the regulator of Vamvoudakis and Lewis (2010).

    python -m experiments.vl2010 --out runs/vl2010
    python -m experiments.vl2010 --gamma2 100 --T 20 --out runs/vl2010-g100

Known dynamics (the identifier holds the true ``C``; the critic learns alone),
the plant's state-dependent input gain ``g(x)``, their probing signal on the
input, ``x(0) = [1, 1]``, ``W_hat(0) = [1, 1, 1]``, ``Q = I``, ``R = 1``,
``dt = 1e-3``, float64. The truth is exact: ``V* = 0.5 x1^2 + x2^2``, so
``W* = [0.5, 0, 1]`` (see ``models.vl2010``). Reports the times for
``||W_hat - W*|| / ||W*||`` to fall below 5% and 1% (for good) and its final
value in ``OUT/summary.json`` and on stdout, with TensorBoard events under
``OUT/tb/`` and, when matplotlib is installed, a figure like theirs (Fig. 6:
the critic's weights; and the state) as ``OUT/fig_critic.png``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

import torchadp as ta
from models import vl2010 as model
from torchadp import metrics
from torchadp.improvement import ModelPolicyImprovement

from ._cli import Parser, optional_figure, remove_new, save_figure

DEFAULTS = dict(T=10.0, dt=1e-3, gamma2=1000.0, ell=1.0, probe_amplitude=1.0, k=1e-3,
                off_trajectory=0, off_spread=1.0, critic="law")


def build_parser() -> argparse.ArgumentParser:
    p = Parser(prog="python -m experiments.vl2010", description=__doc__.split("\n")[0],
               formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    d = DEFAULTS
    p.add_argument("--gamma2", type=float, default=d["gamma2"], help="critic gain (38)")
    p.add_argument("--T", type=float, default=d["T"], help="horizon in s")
    p.add_argument("--dt", type=float, default=d["dt"], help="sample step in s")
    p.add_argument("--ell", type=float, default=d["ell"], help="forgetting rate of (34)")
    p.add_argument("--probe-amplitude", type=float, default=d["probe_amplitude"],
                   help="scale of the Vamvoudakis-Lewis probing signal (0: none)")
    p.add_argument("--off-trajectory", type=int, default=d["off_trajectory"], metavar="N",
                   help="HJB samples a step off the trajectory (ta.OffTrajectorySamples; 0: none)")
    p.add_argument("--off-spread", type=float, default=d["off_spread"],
                   help="their size relative to the largest error seen")
    p.add_argument("--critic", choices=("law", "improvement"), default=d["critic"],
                   help="the critic law (38), or policy improvement through the (known) model "
                        "in its place (torchadp.improvement, no gate: the model is exact)")
    p.add_argument("--out", default="runs/vl2010", help="output directory")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figure")
    return p


def run(settings: dict, logger: ta.Logger | None = None) -> ta.Trajectory:
    """The critic-only run of ``settings`` (keys of :data:`DEFAULTS`)."""
    for key in ("T", "dt", "gamma2", "ell"):
        ta.positive_float(f"--{key}", settings[key])
    f64 = {"dtype": torch.float64}
    ident = ta.Identifier(torch.tensor(model.A, **f64), model.input_gain,
                          model.regressor(), k=settings["k"], C0=model.C_TRUE)
    critic = ta.Critic(model.critic_basis(), model.input_gain, torch.tensor(model.Q, **f64),
                       model.R, W0=model.W0)
    off = settings.get("off_trajectory", 0)
    if off < 0:
        raise ValueError(f"--off-trajectory must be a count >= 0, got {off}")
    law = improvement = None
    if settings.get("critic", "law") == "law":
        law = ta.ParameterEstimationError(
            [critic.W_hat], gain=settings["gamma2"], ell=settings["ell"],
            off_trajectory=ta.OffTrajectorySamples(off, settings.get("off_spread", 1.0)) if off
            else None)
    else:
        improvement = ModelPolicyImprovement(gate=None)
    probe = ta.VamvoudakisLewisProbe((1, 1), amplitude=settings["probe_amplitude"], **f64)
    return ta.simulate(model.dynamics, ta.TrackingController(ident, critic), None, law,
                       torch.tensor(model.X0, **f64),
                       settings["T"], settings["dt"], model.reference, probing=probe,
                       logger=logger, truth={"W": model.W_STAR}, record_every=1,
                       excitation_watch=None, policy_improvement=improvement)


def summarize(tr: ta.Trajectory, settings: dict) -> dict:
    W_star = torch.tensor(model.W_STAR, dtype=tr.W_hat.dtype)
    err = metrics.relative_error(tr.W_hat, W_star)  # (K, 1)
    return {
        "settings": settings,
        "t_w_5pct_s": metrics.settling_time(tr.t, err, 0.05)[0],
        "t_w_1pct_s": metrics.settling_time(tr.t, err, 0.01)[0],
        "w_rel_err_final": err[-1, 0].item(),
        "W_hat": tr.W_hat[-1, 0].tolist(),
        "W_star": model.W_STAR,
        "wall_s": tr.wall_s,
    }


def figure(tr: ta.Trajectory, out: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = tr.t.cpu()
    fig, (ax, bx) = plt.subplots(2, 1, figsize=(7, 6), sharex=True)
    for i, w in enumerate(model.W_STAR):
        line, = ax.plot(t, tr.W_hat[:, 0, i].cpu(), label=f"W{i + 1}")
        ax.axhline(w, ls="--", lw=0.8, color=line.get_color())
    ax.set(title="critic weights W_hat (dashed: the exact W* = [0.5, 0, 1])")
    ax.legend()
    for i in range(2):
        bx.plot(t, tr.x[:, 0, i].cpu(), label=f"x{i + 1}")
    bx.set(title="state x (regulated to 0)", xlabel="t [s]")
    bx.legend()
    return save_figure(fig, out / "fig_critic.png", dpi=110)


def _fmt(value):
    return "never" if value is None else f"{value:.3f} s"


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    settings = {**DEFAULTS, "T": args.T, "dt": args.dt, "gamma2": args.gamma2, "ell": args.ell,
                "probe_amplitude": args.probe_amplitude, "off_trajectory": args.off_trajectory,
                "off_spread": args.off_spread, "critic": args.critic}
    out = Path(args.out)
    before = set(out.rglob("*")) if out.exists() else None
    try:
        out.mkdir(parents=True, exist_ok=True)
        logger = ta.TensorBoardLogger(out / "tb")
        try:
            tr = run(settings, logger)
            summary = summarize(tr, settings)
            logger.log_hyperparams(settings, {"final/w_rel_err": summary["w_rel_err_final"]})
        finally:
            logger.finalize()
    except ValueError as err:
        remove_new(out, before)
        sys.stderr.write(f"{parser.prog}: error: {err}\n")
        return 2
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    print(f"Vamvoudakis & Lewis (2010) regulator, critic alone, Gamma2 = {settings['gamma2']}, "
          f"dt = {settings['dt']}, T = {settings['T']} s")
    print(f"  ||W_hat - W*|| / ||W*|| below 5%: {_fmt(summary['t_w_5pct_s'])}, below 1%: "
          f"{_fmt(summary['t_w_1pct_s'])}, final {summary['w_rel_err_final']:.2e}")
    print(f"  W_hat = {[round(w, 4) for w in summary['W_hat']]}, W* = {model.W_STAR}")
    written = "" if args.no_figures else optional_figure(figure, tr, out)
    print(f"wrote {out / 'summary.json'}, {out / 'tb'}{written}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
