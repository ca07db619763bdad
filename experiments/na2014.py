"""The example of Na & Herrmann (2014), Section V, run end to end.

    python -m experiments.na2014 --scenario noise-free --out runs/na2014
    python -m experiments.na2014 --scenario noise --batch 16 --out runs/na2014-noise

Writes ``OUT/summary.json``, TensorBoard events under ``OUT/tb/`` and, when
matplotlib is installed, the paper's Figs. 1-6 and the policy's cost (Fig. 7) as
``OUT/fig*.png`` (drawn by a second process, :mod:`experiments.na2014_figures`); prints the
results beside the paper's reported values.

Settings the paper gives: ``k = 0.001``, ``ell = 1``, ``Gamma1 = 350``,
``C_hat(0) = 0``, ``Q = I``, ``R = 1``, noise of amplitude 0.1 on the measured
``x1``, ``x2``, removed after 4 s. Settings it leaves open, and our choices:

* ``x(0) = [0, 0]``; ``T = 20`` s (the length of its figures);
* ``W_hat(0) = [1, 1, 1]``: an admissible initial control
  (``ue = -(e1 + 2 e2)``); ``W_hat(0) = 0`` gives no feedback on an open loop
  that is unstable near ``x1 = 0``;
* the critic (``--critic``): by default it learns by **policy improvement
  through the identified model** (``torchadp.improvement.ModelPolicyImprovement``,
  every ``--improve-every 1`` s once ``C_hat`` has settled and the identifier's
  relative online error bound is below ``--improve-gate 0.5``; no probing,
  no projection); the paper's law (38) cannot find the best policy on this
  plant, whose value its quadratic basis cannot hold, and learns only during
  the first transient. ``--critic law`` runs the paper's critic law as printed,
  with the settings below; ``--critic none`` keeps ``W_hat(0)``;
* with ``--critic law``: ``Gamma2 = 0.2`` (the critic adapts far slower than
  the identifier) and ``critic_gate = 0.05``: the critic's weights move only
  while the identifier's online error bound ``||M1||_F / lambda_min(P1)``
  (Remark 3) is below 0.05 (4% of ``||C||_F``). Learning from t = 0 through
  the still-wrong model, as the paper does, diverged in most noise seeds
  (``--critic-gate none`` runs it);
* noise: a new uniform draw every 1 ms (each sample of a 1 kHz sampler);
* ``--scenario probing`` (not the paper's): clean measurements, a sum of 8
  sinusoids (bound 0.5, random phases per run) on the control until 15 s,
  and its own settings, :data:`SCENARIO_GAINS`: the critic law,
  ``Gamma1 = 3000``,
  ``Gamma2 = 1``, the critic learning from t = 0 (no gate), the pair
  ``python -m experiments.compare_laws`` chose for the PEE law on this
  plant, and ``W_hat`` projected onto ``W2`` in ``[-1, 1]``, ``W3`` in
  ``[1.2, 3]`` (``W1`` free: it acts on no control), inside the admissible
  weights (``python -m experiments.na2014_probes admissible``: from
  ``W3 = 1.1`` up at every ``W2`` in ``[-1.1, 1.5]``), so no run leaves them;
* a sampled controller: ``dt = 1e-3`` (1 kHz), the control held between
  samples, the plant integrated by RK4; the filters and laws are discretised
  so that any step is stable (see ``torchadp.Identifier`` and
  ``ParameterEstimationError``).

Reliability: a checkpoint goes to ``OUT/checkpoint.pt`` every
``--checkpoint-every`` simulated seconds, on Ctrl-C (exit status 130) and on a
divergence (exit status 1, ``--on-fault mask`` freezes the faulty run
instead); ``--resume OUT/checkpoint.pt`` continues with the saved settings.
Bad flags exit with status 2 and one line on stderr.
"""

from __future__ import annotations

if __name__ == "__main__":  # the command starts from a module without torch: experiments._command
    from experiments._command import na2014 as _command

    _command()

import argparse
import importlib.util
import json
import math
import sys
import time
import warnings
from pathlib import Path

import torch

import torchadp as ta
from models import na2014 as model
from torchadp import metrics
from torchadp.monitor.charts import LOG10_FLOOR
from torchadp.improvement import ModelPolicyImprovement
from torchadp.improvement.base import GATES

from . import _trial
from ._cli import COMPILE, Parser as _Parser, number_or_none
from ._cli import remove_new as _remove_new
from .na2014_figures import FigureProcess

DEFAULTS = dict(T=20.0, dt=1e-3, k=1e-3, ell=1.0, gamma1=350.0, gamma2=0.2, x0=[0.0, 0.0],
                x0_box=None, critic_lower=None, critic_upper=None,
                w0=[1.0, 1.0, 1.0], noise_until=4.0, noise_hold=1e-3, seed=0, batch=1,
                critic_gate=0.05, device="cpu", dtype="float64", log_every=100,
                checkpoint_every=5.0, on_fault="raise", state_bound=1e6, weight_bound=1e6,
                threads="auto", compile="auto", probe_amplitude=0.5, probe_until=15.0,
                critic="improvement", improve_every=1.0, improve_gate=0.5,
                improve_gate_on="bound", off_trajectory=0,
                input_gain=None, learn_input=0.0, least_squares=None)
#: settings a scenario sets unless their flags are given (the paper's scenarios: DEFAULTS)
SCENARIO_GAINS = {"probing": {"critic": "law", "gamma1": 3000.0, "gamma2": 1.0,
                              "critic_gate": None,
                              "critic_lower": [None, -1.0, 1.2],
                              "critic_upper": [None, 1.0, 3.0]}}
CRITICS = ("improvement", "law", "none")


class _ScenarioDefault:
    """The default of a flag whose value depends on ``--scenario``."""

    def __repr__(self):
        return "the scenario's"


SCENARIO_DEFAULT = _ScenarioDefault()


def scenario_settings(scenario: str) -> dict:
    """:data:`DEFAULTS` with the gains of ``scenario`` (:data:`SCENARIO_GAINS`)."""
    return {**DEFAULTS, **SCENARIO_GAINS.get(scenario, {})}
NOISE = {"noise-free": 0.0, "noise": 0.1, "probing": 0.0}

PAPER = {  # what the paper reports (Section V, Figs. 1-6)
    "c_settle_s": "3.5 (noise-free; slightly faster with noise)",
    "c_err_final": "C_hat reaches C",
    "W_hat": "converges in about 1.5 s; W2 -> 0, W3 -> 1 (W* = [0.5, 0, 1])",
    "e_rms_last_5s": "tracking error converges",
    "lambda_min_P1_min_after_0_5s": "> 0 at all times",
    "lambda_min_P2_final": "large until 2 s (noise-free) / 4 s (noise), then small",
    "critic_regret": "- (its W* = [0.5, 0, 1] has regret 0.105)",
    "improved_at_s": "- (no policy improvement: the critic law (38))",
}


#: what the printed table says of a figure where its key alone would not
LABELS = {"c_err_final": "c_err_final (||C_hat - C||_F)",
          "critic_regret": "critic_regret ((J(W_hat) - J(W_best)) / J(W_best))",
          "improved_at_s": "policy improvements taken (count, last at s)"}


def _threads(text):
    return text if text == "auto" else int(text)


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="python -m experiments.na2014", description=__doc__.split("\n")[0],
                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    d = DEFAULTS
    p.add_argument("--scenario", choices=sorted(NOISE), default="noise-free",
                   help="the paper's two: without noise, or noise on the measured x until "
                        "--noise-until; or 'probing': clean measurements and a "
                        "sum-of-sinusoids probing signal on the control")
    p.add_argument("--probe-amplitude", type=float, default=d["probe_amplitude"],
                   help="bound of the probing signal (scenario probing)")
    p.add_argument("--probe-until", type=float, default=d["probe_until"],
                   help="the probing fades out over 1 s to this time, s (scenario probing)")
    p.add_argument("--T", type=float, default=d["T"], help="horizon in s")
    p.add_argument("--dt", type=float, default=d["dt"], help="sample step in s")
    p.add_argument("--k", type=float, default=d["k"], help="filter constant of (4)")
    p.add_argument("--ell", type=float, default=d["ell"], help="forgetting rate of (5), (34)")
    probing = SCENARIO_GAINS["probing"]
    p.add_argument("--gamma1", type=float, default=SCENARIO_DEFAULT,
                   help=f"identifier gain (7): {d['gamma1']:g}, {probing['gamma1']:g} with "
                        f"--scenario probing")
    p.add_argument("--least-squares", type=number_or_none, default=d["least_squares"],
                   metavar="DELTA",
                   help="the identifier law in its least-squares form (ParameterEstimationError"
                        "(least_squares=DELTA), recursive above 32 features), --gamma1 then a "
                        "rate in 1/s; 'none' (default): the paper's law")
    p.add_argument("--gamma2", type=float, default=SCENARIO_DEFAULT,
                   help=f"critic gain (38): {d['gamma2']:g}, {probing['gamma2']:g} with "
                        f"--scenario probing")
    p.add_argument("--x0", type=float, nargs=2, metavar=("X1", "X2"), default=d["x0"],
                   help="initial state")
    p.add_argument("--x0-box", type=float, default=d["x0_box"], metavar="H",
                   help="initial states drawn per run, uniformly in [-H, H]^2 from --seed "
                        "(in place of --x0)")
    p.add_argument("--w0", type=float, nargs=3, metavar=("W1", "W2", "W3"), default=d["w0"],
                   help="initial critic weights (must give a stabilising control)")
    p.add_argument("--noise", type=float, default=None,
                   help="noise amplitude (default: 0 noise-free, 0.1 noise)")
    p.add_argument("--noise-until", type=float, default=d["noise_until"],
                   help="the noise stops at this time, s")
    p.add_argument("--noise-hold", type=float, default=d["noise_hold"],
                   help="how long each noise draw is held, s")
    p.add_argument("--seed", type=int, default=d["seed"], help="noise seed (run b: its own draws)")
    p.add_argument("--batch", type=int, default=d["batch"],
                   help="independent runs (noise realisations) at once")
    p.add_argument("--critic", choices=CRITICS, default=SCENARIO_DEFAULT,
                   help="how the critic learns: 'improvement', policy improvement through the "
                        "identified model (torchadp.improvement; no critic law), or 'law', the "
                        "paper's critic law (38) with --gamma2, --critic-gate and the bounds, or "
                        "'none': W_hat stays --w0 (a baseline) "
                        f"({d['critic']}; law with --scenario probing)")
    p.add_argument("--improve-every", type=float, default=d["improve_every"],
                   help="simulated seconds between policy improvements (--critic improvement)")
    p.add_argument("--improve-gate", type=number_or_none, default=d["improve_gate"],
                   help="relative online error bound of the identifier below which the policy "
                        "is improved once C_hat has settled; 'none': from the first "
                        "improvement (--critic improvement)")
    p.add_argument("--improve-gate-on", choices=GATES, default=d["improve_gate_on"],
                   help="what --improve-gate is compared with: the relative error bound, or the "
                        "identifier's relative prediction residual (the test for a generic "
                        "regressor, whose bound stays far above any gate)")
    p.add_argument("--input-gain", type=float, default=d["input_gain"], metavar="G",
                   help="the input gain the controller is given (the plant's is 2: B = [0, "
                        "2]^T); default the plant's")
    p.add_argument("--learn-input", type=float, default=d["learn_input"], metavar="F",
                   help="learn the input gain with C_hat, in the box of the given one -+ F of "
                        "itself (ta.InputGainSet.relative); 0: taken as given")
    p.add_argument("--off-trajectory", type=int, default=d["off_trajectory"], metavar="N",
                   help="with --critic law: N HJB samples a step off the trajectory "
                        "(ta.OffTrajectorySamples; eager only); 0: none")
    p.add_argument("--critic-lower", type=number_or_none, nargs=3, metavar=("W1", "W2", "W3"),
                   default=SCENARIO_DEFAULT,
                   help="the critic law projects W_hat onto this lower bound ('none': no bound "
                        "on that weight); none, or none -1 1.2 with --scenario probing")
    p.add_argument("--critic-upper", type=number_or_none, nargs=3, metavar=("W1", "W2", "W3"),
                   default=SCENARIO_DEFAULT,
                   help="and this upper bound; none, or none 1 3 with --scenario probing")
    p.add_argument("--critic-gate", type=number_or_none, default=SCENARIO_DEFAULT,
                   help=f"identifier error bound below which the critic learns; 'none': always "
                        f"({d['critic_gate']:g}; none with --scenario probing)")
    p.add_argument("--device", default=d["device"], help="torch device, e.g. cpu or cuda")
    p.add_argument("--dtype", choices=["float32", "float64"], default=d["dtype"],
                   help="floating-point type of the whole run")
    p.add_argument("--log-every", type=int, default=d["log_every"],
                   help="steps between TensorBoard points")
    p.add_argument("--checkpoint-every", type=float, default=d["checkpoint_every"],
                   help="simulated seconds between checkpoints (OUT/checkpoint.pt); 0: none")
    p.add_argument("--on-fault", choices=["raise", "mask"], default=d["on_fault"],
                   help="on a non-finite or out-of-bound signal: stop, or freeze that run")
    p.add_argument("--state-bound", type=float, default=d["state_bound"],
                   help="a state, measurement or control entry beyond this is a fault")
    p.add_argument("--weight-bound", type=float, default=d["weight_bound"],
                   help="a C_hat or W_hat entry beyond this is a fault")
    p.add_argument("--threads", type=_threads, default=d["threads"],
                   help="eager: intra-op threads, 'auto' (one below 2048 runs, torch's default "
                        "from there) or a number; compiled: the threads the chunks run the batch "
                        "in, 'auto' (one per core, at most one per 512 runs) or a number")
    p.add_argument("--compile", choices=sorted(COMPILE), default=d["compile"],
                   help="run the loop in compiled chunks and the policy improvement's rollouts "
                        "packaged: 'auto' for runs of 10,000 steps or more, the first run of a "
                        "shape eager while its packages build in the background, later "
                        "processes loading them in milliseconds (torchadp.aot); 'on': build "
                        "and wait (about 15 s a package); 'off': eager, autograd")
    p.add_argument("--resume", metavar="PATH", default=None,
                   help="continue from a checkpoint; its settings are used, other flags ignored")
    p.add_argument("--out", default=None, help="output folder (default runs/na2014, or the "
                                               "checkpoint's folder with --resume)")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.add_argument("--quiet", action="store_true",
                   help="no progress bar (there is none either when stdout is not a terminal)")
    return p


#: flags that must be finite and > 0 (the library checks them too, but by its own names)
POSITIVE = ("T", "dt", "k", "ell", "gamma1", "gamma2", "noise_until", "noise_hold",
            "state_bound", "weight_bound", "probe_until", "improve_every")


def _flag(key):
    return "--" + key.replace("_", "-")


def settings_from_args(args) -> dict:
    """The run's settings from the parsed flags; a bad value raises ValueError naming its flag."""
    defaults = scenario_settings(args.scenario)
    s = {key: getattr(args, key) for key in DEFAULTS}
    s.update({key: defaults[key] for key, value in s.items() if value is SCENARIO_DEFAULT})
    s["scenario"] = args.scenario
    s["noise"] = NOISE[args.scenario] if args.noise is None else args.noise
    for key in POSITIVE:
        if not (math.isfinite(s[key]) and s[key] > 0):
            raise ValueError(f"{_flag(key)} must be a finite number > 0, got {s[key]!r}")
    for key in ("critic_gate", "improve_gate"):
        if s[key] is not None and not (math.isfinite(s[key]) and s[key] > 0):
            raise ValueError(f"{_flag(key)} must be a finite number > 0 or 'none', got "
                             f"{s[key]!r}")
    if s["probe_amplitude"] < 0 or not math.isfinite(s["probe_amplitude"]):
        raise ValueError(f"--probe-amplitude must be a finite amplitude >= 0, got "
                         f"{s['probe_amplitude']!r}")
    for key in ("critic_lower", "critic_upper"):  # an infinite entry is no bound: None
        if s[key] is not None:
            if any(v is not None and math.isnan(v) for v in s[key]):
                raise ValueError(f"{_flag(key)} must be numbers, got {s[key]!r}")
            s[key] = [None if v is None or math.isinf(v) else v for v in s[key]]
    lower, upper = (_bound(s["critic_lower"], -math.inf), _bound(s["critic_upper"], math.inf))
    if lower is not None and upper is not None and any(a > b for a, b in zip(lower, upper)):
        raise ValueError(f"--critic-lower must not exceed --critic-upper, got "
                         f"{s['critic_lower']} and {s['critic_upper']}")
    if s["x0_box"] is not None and not (math.isfinite(s["x0_box"]) and s["x0_box"] > 0):
        raise ValueError(f"--x0-box must be a finite number > 0, got {s['x0_box']!r}")
    if s["noise"] < 0 or not math.isfinite(s["noise"]):
        raise ValueError(f"--noise must be a finite amplitude >= 0, got {s['noise']!r}")
    if s["least_squares"] is not None and not (math.isfinite(s["least_squares"])
                                               and s["least_squares"] > 0):
        raise ValueError(f"--least-squares must be a finite number > 0 or 'none', got "
                         f"{s['least_squares']!r}")
    if s["off_trajectory"] < 0:
        raise ValueError(f"--off-trajectory must be a count >= 0, got {s['off_trajectory']!r}")
    for key in ("batch", "log_every"):
        if s[key] < 1:
            raise ValueError(f"{_flag(key)} must be >= 1, got {s[key]!r}")
    if s["checkpoint_every"] < 0 or not math.isfinite(s["checkpoint_every"]):
        raise ValueError(f"--checkpoint-every must be >= 0 seconds, got {s['checkpoint_every']!r}")
    if s["threads"] != "auto" and s["threads"] < 1:
        raise ValueError(f"--threads must be 'auto' or >= 1, got {s['threads']!r}")
    return s


def build(settings: dict, logger: ta.Logger | None = None, checkpoint_path=None,
          regressor: ta.bases.Basis | None = None, **options) -> ta.OnlineLoop:
    """The experiment's online loop, ready to run (or to load a checkpoint into).

    ``regressor``: a generic identifier regressor in place of the plant's own
    ``f(x)`` (``C_hat(0) = 0``; the loop then has no truth for ``C``).
    ``options`` override :class:`~torchadp.OnlineLoop` arguments (e.g.
    ``compile=True``, ``guard=None``).
    """
    s = settings
    dtype = getattr(torch, s["dtype"])
    try:
        device = torch.device(s["device"])
        torch.empty(0, device=device)
    except (RuntimeError, AssertionError) as err:
        raise ValueError(f"device {s['device']!r} is not available here: {err}") from None
    like = dict(dtype=dtype, device=device)
    A, B = torch.tensor(model.A, **like), given_input(s, like)
    Bn = s["batch"]
    input_set = (ta.InputGainSet.relative(B, s["learn_input"]) if s.get("learn_input")
                 else None)
    f = model.regressor() if regressor is None else regressor
    identifier = ta.Identifier(A, B, f.to(**like), k=s["k"], batch_size=Bn,
                               input_set=input_set)
    critic = ta.Critic(model.critic_basis().to(**like), B, model.Q, model.R, W0=s["w0"],
                       batch_size=Bn)
    controller = ta.TrackingController(identifier, critic)
    id_law = ta.ParameterEstimationError([identifier.C_hat], gain=s["gamma1"], ell=s["ell"],
                                         least_squares=s.get("least_squares"),
                                         **identifier.bounds)
    critic_law = improvement = None
    if s.get("critic", "law") == "law":  # checkpoints from before the option: the law
        critic_law = ta.ParameterEstimationError(
            [critic.W_hat], gain=s["gamma2"], ell=s["ell"],
            lower=_bound(s.get("critic_lower"), -math.inf),
            upper=_bound(s.get("critic_upper"), math.inf),
            off_trajectory=ta.OffTrajectorySamples(s["off_trajectory"])
            if s.get("off_trajectory") else None)
    elif s["critic"] == "improvement":
        improvement = ModelPolicyImprovement(every=s["improve_every"], gate=s["improve_gate"],
                                             gate_on=s.get("improve_gate_on", "bound"),
                                             compile=COMPILE[s.get("compile", "off")])
    noise = None
    if s["noise"] > 0:
        noise = ta.HeldUniformNoise(s["noise"], s["noise_hold"], s["noise_until"], (Bn, 2),
                                    seed=s["seed"], **like)
    probe = None
    if s.get("scenario") == "probing" and s["probe_amplitude"] > 0:
        probe = ta.SumOfSinusoids(s["probe_amplitude"], (Bn, 1), n_frequencies=8,
                                  seed=s["seed"], until=s["probe_until"],
                                  fade_time=min(1.0, s["probe_until"]), **like)
    record_every = max(1, round(0.01 / ta.positive_float("dt", s["dt"])))
    # the critic's truth is the best policy in its basis (the paper's W* is not optimal here)
    truth = {"W": torch.tensor(model.W_BEST)}
    if regressor is None:
        truth["C"] = joint_truth(s)
    guard = ta.FaultGuard(s["state_bound"], s["weight_bound"], s["on_fault"])
    every = s["checkpoint_every"] if checkpoint_path is not None and s["checkpoint_every"] else None
    loop_options = dict(measurement_noise=noise, probing=probe,
                        critic_gate=s["critic_gate"] if critic_law is not None else None,
                        policy_improvement=improvement,
                        logger=logger,
                        log_every=s["log_every"], record_every=record_every, truth=truth,
                        guard=guard, checkpoint_path=checkpoint_path, checkpoint_every=every,
                        metadata={"settings": dict(s)}, threads=s.get("threads", "auto"),
                        compile=COMPILE[s.get("compile", "off")])
    loop_options.update(options)
    return ta.OnlineLoop(model.dynamics, controller, id_law, critic_law, initial_states(s, like),
                         s["T"], s["dt"],
                         model.reference, **loop_options)


def run_flags(flags, **options) -> tuple[dict, ta.OnlineLoop, ta.Trajectory, float]:
    """``(settings, loop, trajectory, wall_s)``: a fresh loop of the command-line ``flags``, run.

    For the studies that compare settings; ``options`` as for :func:`build`.
    """
    settings = settings_from_args(build_parser().parse_args(list(flags)))
    loop = build(settings, **options)
    started = time.perf_counter()
    tr = loop.run()
    return settings, loop, tr, time.perf_counter() - started


def _bound(entries, unbounded):
    """A bound of the settings (None entries: unbounded) as the law takes it, or None."""
    return None if entries is None else [unbounded if v is None else v for v in entries]


def initial_states(settings: dict, like: dict):
    """``x(0)``: ``--x0``, or ``(B, 2)`` draws in ``[-H, H]^2`` with ``--x0-box H``."""
    H = settings.get("x0_box")
    if H is None:
        return torch.tensor(settings["x0"], **like)
    g = torch.Generator().manual_seed(settings["seed"] + 12345)  # not the noise's stream
    draws = torch.rand(settings["batch"], 2, generator=g, dtype=torch.float64)
    return ((2 * draws - 1) * H).to(**like)


def run(settings: dict, logger: ta.Logger | None = None):
    """Build and run the experiment; returns ``(summary, trajectory)``."""
    loop = build(settings, logger)
    tr = loop.run()
    return summarize(tr, settings, threads=loop.threads), tr


def _finite_or_none(values):
    return [v if math.isfinite(v) else None for v in values]


#: the per-run figures of a summary
SUMMARY_KEYS = ("C_hat", "W_hat", "c_err_final", "c_settle_s", "e_rms_last_5s",
                "lambda_min_P1_min_after_0_5s", "lambda_min_P2_final", "J_W_hat",
                "critic_regret", "critic_admissible", "improved_at_s", "input_gain_final")


def given_input(s: dict, like: dict) -> torch.Tensor:
    """The input matrix the controller is given: the plant's ``B``, or ``[0, input_gain]^T``."""
    if s.get("input_gain") is None:
        return torch.tensor(model.B, **like)
    return torch.tensor([[0.0], [float(s["input_gain"])]], **like)


def joint_truth(s: dict) -> torch.Tensor:
    """What ``C_hat`` estimates: ``C``, and below it, where the input gain is learnt,
    ``D = (B - B_given)^T``."""
    C = torch.tensor(model.C_TRUE)
    if not s.get("learn_input"):
        return C
    return torch.cat([C, (torch.tensor(model.B) - given_input(s, {})).mT.to(C)])


def critic_cost(W_hat: torch.Tensor) -> dict:
    """``J(W_hat)``, the regret ``(J(W_hat) - J_best) / J_best`` and admissibility, per run.

    ``J`` is ``models.na2014.policy_cost`` (in float64); a run whose weights are
    not finite or whose policy is not admissible gets None for ``J`` and the
    regret.
    """
    W = W_hat.detach().to(device="cpu", dtype=torch.float64)
    finite = torch.isfinite(W).all(-1)
    J = torch.full((W.shape[0],), float("inf"), dtype=torch.float64)
    if finite.any():
        # each distinct weight vector once (a policy improvement's W_hat holds between steps)
        distinct, where = torch.unique(W[finite], dim=0, return_inverse=True)
        with torch.inference_mode():  # a judge, not differentiated: cheaper per operation
            J[finite] = model.policy_cost(distinct)[0][where]
    ok = torch.isfinite(J)
    return {"J_W_hat": [float(j) if o else None for j, o in zip(J.tolist(), ok.tolist())],
            "critic_regret": [float((j - model.J_BEST) / model.J_BEST) if o else None
                              for j, o in zip(J.tolist(), ok.tolist())],
            "critic_admissible": ok.tolist()}


def summarize(tr: ta.Trajectory, settings: dict, threads: int | None = None,
              divergence: ta.Divergence | None = None, curve_every_s: float = 0.5) -> dict:
    """The figures of merit of the paper's example, per run (see :mod:`torchadp.metrics`).

    For a run that diverged, ``tr`` is the part recorded before the fault
    (``Divergence.trajectory``) and ``divergence`` goes into the summary.
    ``critic_regret_curve``: ``J(W_hat(t))`` and the regret of run 0 every
    ``curve_every_s`` s (lists ``t``, ``step``, the loop's sample index,
    ``J`` and ``regret``; None where not admissible).
    """
    C = torch.tensor(model.C_TRUE, dtype=tr.C_hat.dtype, device=tr.C_hat.device)
    t = tr.t.to(tr.C_hat.device)
    B = tr.C_hat.shape[1]
    per_run = {key: [None] * B for key in SUMMARY_KEYS}
    curve = {"t": [], "step": [], "J": [], "regret": []}
    if len(t):
        # the runs' final weights and run 0's curve in one batched evaluation
        stride = max(1, round(curve_every_s / float(t[1] - t[0]))) if len(t) > 1 else 1
        idx = list(range(0, len(t), stride))
        judged = critic_cost(torch.cat([tr.W_hat[-1], tr.W_hat[idx, 0]]))
        curve["t"] = tr.t[idx].tolist()
        curve.update(step=[round(v / settings["dt"]) for v in curve["t"]],
                     J=judged["J_W_hat"][B:], regret=judged["critic_regret"][B:])
        # ||C_hat - C||_F, (K, B), of the plant's rows (not a learnt input gain's)
        c_err = metrics.relative_error(tr.C_hat[..., :C.shape[0], :], C) * C.norm()
        per_run = {
            "C_hat": tr.C_hat[-1].tolist(),
            "W_hat": tr.W_hat[-1].tolist(),
            "c_err_final": c_err[-1].tolist(),
            "c_settle_s": metrics.settling_time(t, c_err, 0.05 * C.norm()),
            "e_rms_last_5s": metrics.rms_last(t, tr.e, 5.0).tolist(),
            "lambda_min_P1_min_after_0_5s": _finite_or_none(
                metrics.min_after(t, tr.excitation_identifier, 0.5).tolist()),
            # no critic law (policy improvement, or none): no P2 to report
            "lambda_min_P2_final": tr.excitation_critic[-1].tolist()
            if settings.get("critic", "law") == "law" else [None] * tr.C_hat.shape[1],
            **{k: v[:B] for k, v in judged.items()},
            # the times at which the policy improvement gave each run new weights
            "improved_at_s": [[h["t"] for h in tr.extra.get("improvements", []) if h["taken"][b]]
                              for b in range(tr.C_hat.shape[1])],
            # the input gain the control used at the end (given, or learnt)
            "input_gain_final": (given_input(settings, {}).to(tr.C_hat)[1, 0]
                                 + tr.C_hat[-1, :, C.shape[0]:, 1].sum(-1)
                                 if settings.get("learn_input")
                                 else given_input(settings, {}).to(tr.C_hat)[1, 0].expand(
                                     tr.C_hat.shape[1])).tolist(),
        }
    if tr.C_hat.shape[1] == 1:
        per_run = {key: value[0] for key, value in per_run.items()}
    summary = {"settings": dict(settings), "C_true": model.C_TRUE, "W_star": model.W_STAR,
               "W_best": model.W_BEST, "J_best": model.J_BEST, "J_W0": model.J_W0,
               **per_run, "masked_runs": sorted(tr.extra.get("masked", {})),
               "wall_s": tr.wall_s, "steps": tr.steps,
               "improvement_s": tr.extra.get("improvement_s", 0.0),
               "threads": threads or torch.get_num_threads(),
               "chunk_threads": tr.extra.get("chunk_threads", 1),
               "simulated_s": float(t[-1]) if len(t) else 0.0,
               "critic_regret_curve": curve}
    if divergence is not None:
        summary["divergence"] = {"time": divergence.time, "step": divergence.step,
                                 "run": divergence.run, "signal": divergence.signal,
                                 "message": str(divergence),
                                 "checkpoint": None if divergence.checkpoint is None
                                 else str(divergence.checkpoint)}
    return summary


#: the figures a trial reports as it goes (``critic_regret`` costs 0.5 s: at its end only);
#: ``cost`` is the tracking cost ``int e^T Q e + u^T R u dt`` so far
PROGRESS_KEYS = ("c_err_final", "e_rms_last_5s", "cost")
#: the figures a trial ends with (per-run lists: their mean and ``<key>_worst``)
TRIAL_KEYS = ("c_err_final", "c_settle_s", "e_rms_last_5s", "lambda_min_P1_min_after_0_5s",
              "lambda_min_P2_final", "J_W_hat", "critic_regret")


def trial_parser() -> argparse.ArgumentParser:
    """A trial's parameters (:mod:`experiments._trial`): this command's flags, outputs aside."""
    return build_parser()


def trial_settings(config: dict) -> dict:
    """The settings of a trial's ``config``; ``ValueError`` naming a bad parameter or value."""
    return settings_from_args(_trial.parse(build_parser(), config))


def _progress(tr: ta.Trajectory) -> dict:
    C = torch.tensor(model.C_TRUE, dtype=tr.C_hat.dtype)
    figures = {"c_err_final": (tr.C_hat[-1, :, :C.shape[0]] - C).flatten(1).norm(dim=1).tolist(),
               "e_rms_last_5s": metrics.rms_last(tr.t, tr.e, 5.0).tolist(),
               "cost": metrics.tracking_cost(tr.t, tr.e, tr.u, model.Q, model.R).tolist()}
    if tr.C_hat.shape[1] == 1:
        figures = {k: v[0] for k, v in figures.items()}
    return {"time_s": float(tr.t[-1]), **_trial.scalars(figures, PROGRESS_KEYS)}


def trial(config: dict, report, log_dir=None) -> dict:
    """One run of ``config`` (this command's flags by name) as a trial of a sweep.

    Reports :data:`PROGRESS_KEYS` every simulated second, returns
    :data:`TRIAL_KEYS`, ``cost`` and ``diverged``, ``diverged_at_s``, ``time_s``
    (how far it ran), ``wall_s``, ``masked_runs`` (see :mod:`experiments._trial`).
    """
    settings = trial_settings(config)

    def progress(loop):
        if loop.step < loop.N:  # the figures at T come with the summary
            report(_progress(loop.recorded()))

    logger = None if log_dir is None else ta.TensorBoardLogger(log_dir, run="estimates")
    try:
        loop = build(settings, logger, callback=progress)
        divergence = None
        with warnings.catch_warnings():  # a masked run is counted in the figures
            warnings.filterwarnings("ignore", message="masked: ", category=RuntimeWarning)
            try:
                tr = loop.run()
            except ta.Divergence as err:
                tr, divergence = err.trajectory, err
        summary = summarize(tr, settings, loop.threads, divergence=divergence)
    finally:
        if logger is not None:
            logger.finalize()
    return {**_trial.scalars(summary, TRIAL_KEYS), "cost": _progress(tr)["cost"] if len(tr.t)
            else None, "time_s": summary["simulated_s"],
            "diverged": divergence is not None,
            "diverged_at_s": None if divergence is None else divergence.time,
            "masked_runs": len(summary["masked_runs"]), "wall_s": summary["wall_s"]}


def _fmt(value):
    if value is None:
        return "never"
    if isinstance(value, list):
        if value and isinstance(value[0], list):
            return "[" + ", ".join(_fmt(v) for v in value) + "]"
        return "[" + ", ".join(f"{v:.3g}" for v in value) + "]"
    return f"{value:.3g}"


def _spread(values):
    """``median [min, max]`` over runs, componentwise for vectors."""
    v = torch.tensor([math.inf if x is None else x for x in values], dtype=torch.float64)
    if v.ndim == 1:
        return f"{v.median():.3g} [{v.min():.3g}, {v.max():.3g}]"
    return "[" + ", ".join(_spread(v[:, i].tolist()) for i in range(v.shape[1])) + "]"


def table(summary: dict) -> str:
    """Results beside the paper's; with a batch, the median and range over runs."""
    B = summary["settings"]["batch"]
    masked = summary.get("masked_runs", [])
    kept = [b for b in range(B) if b not in masked]
    if B == 1:
        head = "this run (masked)" if masked else "this run"
    else:
        head = f"median [min, max] of {len(kept)} runs" + (
            f" ({len(masked)} of {B} masked, left out)" if masked else "")
    rows = [("quantity", head, "paper")]
    keys = ["c_settle_s", "c_err_final", "W_hat", "e_rms_last_5s",
            "lambda_min_P1_min_after_0_5s", "lambda_min_P2_final", "critic_regret"]
    if summary["settings"].get("critic", "law") == "improvement":
        keys.append("improved_at_s")
    for key in keys:
        if key == "improved_at_s":
            times = [summary[key]] if B == 1 else [summary[key][b] for b in kept]
            counts = [len(v) for v in times]
            lasts = [v[-1] for v in times if v]
            value = (f"{counts[0]}" if B == 1 else _spread(counts)) + (
                f", last at {_fmt(lasts[0]) if B == 1 else _spread(lasts)}" if lasts else "")
        elif B == 1:
            value = _fmt(summary[key])
        else:
            value = _spread([summary[key][b] for b in kept]) if kept else "-"
        if value == "never" and key != "c_settle_s":
            value = "-"  # no sample in the figure's window (a short run)
        rows.append((LABELS.get(key, key), value, PAPER[key]))
    rows.append(("wall_s / steps", f"{summary['wall_s']:.2f} / {summary['steps']}"
                 + (f" ({summary['improvement_s']:.2f} s of it improving the policy)"
                    if summary.get("improvement_s") else ""), "-"))
    width = [max(len(r[i]) for r in rows) for i in range(2)]
    return "\n".join(f"{a:<{width[0]}}  {b:<{width[1]}}  {c}" for a, b, c in rows)


def figure_data(tr: ta.Trajectory) -> dict:
    """Run 0's signals (numpy arrays) and the model's constants, for :mod:`.na2014_figures`."""
    run0 = {key: getattr(tr, key)[:, 0].detach().cpu().numpy()
            for key in ("C_hat", "W_hat", "excitation_identifier", "excitation_critic",
                        "x", "xd", "e", "u")}
    run0["C_hat"] = run0["C_hat"][:, :len(model.C_TRUE)]  # (a learnt input gain's rows apart)
    return {"t": tr.t.cpu().numpy(), **run0, "C_true": model.C_TRUE, "W_star": model.W_STAR,
            "W_best": model.W_BEST, "J_best": model.J_BEST, "J_W0": model.J_W0}


def _findings(caught) -> list[str]:
    """Loss-of-excitation reports, for the printed summary; other warnings are shown as usual."""
    findings = []
    for w in caught:
        if issubclass(w.category, ta.ExcitationWarning):
            findings.append(str(w.message))
        else:
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    return findings


def main(argv=None, painter: FigureProcess | None = None) -> int:
    """The command; ``painter``: a figures' process started already (:mod:`experiments._command`).

    The packages a first run builds in the background start building when
    the command ends, not when its loop does (:func:`torchadp.aot.deferred`):
    beside the summary and the figures they would slow them.
    """
    with ta.aot.deferred():
        return _main(argv, painter)


def _main(argv, painter) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)

    def fail(message, code):
        if painter is not None:
            painter.stop()
        sys.stderr.write(f"{parser.prog}: {message}\n")
        return code

    loop = checkpoint = out = None
    before = set()
    plots = not args.no_figures and importlib.util.find_spec("matplotlib") is not None
    if painter is not None and not plots:
        painter.stop()
        painter = None
    try:
        if args.resume:
            try:
                state = torch.load(args.resume, weights_only=True)
                settings = state["metadata"]["settings"]
            except (OSError, RuntimeError, KeyError, TypeError) as err:
                raise ValueError(f"--resume {args.resume!r} is not a checkpoint of this "
                                 f"experiment: {err}") from None
        else:
            state, settings = None, settings_from_args(args)
        out = Path(args.out or (Path(args.resume).parent if args.resume else "runs/na2014"))
        before = set(out.rglob("*")) if out.exists() else None
        out.mkdir(parents=True, exist_ok=True)
        if plots and painter is None:  # started first: its imports run beside the loop's
            painter = FigureProcess()
        checkpoint = out / "checkpoint.pt"
        logger = ta.TensorBoardLogger(out / "tb", run="estimates",
                                      purge_step=None if state is None else state["step"] + 1)
        try:
            loop = build(settings, logger, checkpoint,
                         progress=not args.quiet and sys.stdout.isatty())
            if state is not None:
                loop.load_state_dict(state)
            try:
                with warnings.catch_warnings(record=True) as caught:
                    warnings.simplefilter("always")
                    tr = loop.run()
                findings = _findings(caught)
                if painter is not None:  # Figs. 1-6 drawn there while the summary is made here
                    painter.send((str(out), figure_data(tr)))
            except ta.Divergence as err:
                # a diverged run is a result: its summary, with the divergence, is written
                (out / "summary.json").write_text(json.dumps(
                    summarize(err.trajectory, settings, loop.threads, divergence=err), indent=2))
                raise
            summary = summarize(tr, settings, loop.threads)
            finals = {f"final/{key}": float(torch.tensor(summary[key]).float().mean())
                      for key in ("c_err_final", "e_rms_last_5s")}
            regret = summary["critic_regret"]
            regrets = [r for r in (regret if isinstance(regret, list) else [regret])
                       if r is not None]
            finals["final/critic_regret_worst"] = max(regrets) if regrets else math.nan
            logger.log_hyperparams(settings, finals)
            cost = summary["critic_regret_curve"]
            if painter is not None:
                painter.send(cost)
            prefix = "run0/" if settings["batch"] > 1 else ""
            for step, J, r in zip(cost["step"], cost["J"], cost["regret"]):
                if J is not None:  # not admissible: no point
                    logger.log_metrics({f"{prefix}critic/J_W_hat": J, f"{prefix}critic/regret": r,
                                        f"{prefix}truth/log10_critic_regret":
                                        math.log10(abs(r)) if r else LOG10_FLOOR}, step=step)
        finally:
            logger.finalize()
    except ValueError as err:
        code = fail(f"error: {err}", 2)  # the figures' process stopped first
        _remove_new(out, before)  # a refused run leaves nothing behind
        return code
    except ta.Divergence as err:
        return fail(f"diverged: {err}; the summary is in {out / 'summary.json'}", 1)
    except KeyboardInterrupt:
        if loop is None or loop.step < 0:
            return fail("interrupted before the first step", 130)
        return fail(f"interrupted at step {loop.step}; resume with --resume {checkpoint}", 130)
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    print(f"Na & Herrmann (2014), scenario {settings['scenario']}, batch {settings['batch']}, "
          f"{settings['dtype']} on {settings['device']}")
    print(table(summary))
    if tr.extra.get("masked"):
        print(f"masked runs (step, time, signal): {tr.extra['masked']}")
    for text in findings:
        print(f"finding: {text}")
    written = []
    if painter is not None:
        try:
            written = painter.wait()
        except RuntimeError as err:
            return fail(f"error: {err}", 1)
    elif not args.no_figures:
        print("matplotlib is not installed: figures skipped (pip install '.[plots]')")
    print(f"wrote {out / 'summary.json'}, {out / 'tb'}" + (f", {len(written)} figures" if written else ""))
    return 0
