"""A two-link arm simulated by MuJoCo, tracked by the real plant's controller: learning on and off.

``python -m experiments.mujoco_arm [--T 20] [--eager] [--realtime] [--out runs/mujoco_arm]``

The plant is ``models.two_link_arm`` (4 states, 2 motors) in MuJoCo, driven
through :class:`torchadp.runtime.mujoco_plant.MujocoPlant`: the controller
(:class:`torchadp.SampledController`, compiled unless ``--eager``) is called
every millisecond with ``(qpos, qvel)`` and its torques are held over the 5
physics steps to the next sample. The controller knows ``q' = q_dot`` and a
rough constant input gain (``M(0)^-1`` 30% low; the true one is ``M(q)^-1``).

* **learning**: the identifier law learns ``C_hat`` of the physics' terms
  (``two_link_arm.regressor``), and the policy improvement (its searches in a
  worker process, waited for at each sample: the simulated arm runs faster
  than real time; with ``--realtime`` each sample keeps the wall clock and
  nothing waits) improves the quadratic critic from the LQR of what is known.
  Its gate is off (``gate=None``): the model is an approximation (the gain's
  posture dependence is not in the regressor), and the identifier's relative
  error bound stays above the default 0.5.
* **baseline**: the same controller with learning off (``C_hat = 0``, the
  critic at its initial LQR).

Printed: the tracking RMS of the joint angles over the last 5 s of each, their
ratio, the controller's call latency (median, p99) and the improvements taken.
Written under ``--out``: ``arm.png`` (the joint angles against the reference,
and the tracking error, both runs) unless ``--no-figures``, and TensorBoard
charts in ``tb/`` (``tracking/`` and ``control/`` of each run: the joint errors, the
log10 of their norm, the torques).
"""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path

import numpy as np

#: the policy improvement's rollouts: the closed loop's time constants are a few
#: milliseconds (Q / R = 1000, gains of M^-1 about 90), so a short horizon, a fine step
HORIZON, ROLLOUT_DT = 1.0, 5e-3


def controller(learn: bool, compile: bool, logger=None, improve: bool = True):
    """The arm's :class:`torchadp.SampledController`, learning or not (``improve=False``: the
    identifier law alone, no policy improvement)."""
    import scipy.linalg
    import torch

    import torchadp as ta
    from models import two_link_arm as arm
    from models.linear import quadratic_weights
    from torchadp.bases import Polynomial
    from torchadp.improvement import ModelPolicyImprovement

    like = dict(dtype=torch.float64)
    B = torch.tensor(arm.rough_input_gain(), **like)
    ident = ta.Identifier(torch.tensor(arm.A, **like), B, arm.regressor(), k=arm.DT)
    P0 = scipy.linalg.solve_continuous_are(arm.A, B.numpy(), arm.Q, arm.R)
    critic = ta.Critic(Polynomial(arm.n, 2, min_degree=2), B, arm.Q, arm.R,
                       W0=quadratic_weights(P0))
    tracking = ta.TrackingController(ident, critic)
    law = ta.ParameterEstimationError([ident.C_hat], gain=1000.0) if learn else None
    improvement = (ModelPolicyImprovement(gate=None, horizon=HORIZON, dt=ROLLOUT_DT)
                   if learn and improve else None)
    return ta.SampledController(tracking, law, None, arm.DT, arm.reference, compile=compile,
                                policy_improvement=improvement, logger=logger)


def run(learn: bool, T: float, compile: bool, logger=None, realtime: bool = False) -> dict:
    """One run from rest: the record of :meth:`MujocoPlant.run` and the controller's figures."""
    from models import two_link_arm as arm
    from torchadp.runtime.mujoco_plant import MujocoPlant

    sc = controller(learn, compile, logger)
    plant = MujocoPlant(arm.XML, arm.DT)
    plant.reset()
    try:
        with warnings.catch_warnings():  # (the excitation report is counted in sc.counts)
            warnings.simplefilter("ignore")
            record = plant.run(sc, T, record_every=10, realtime=realtime)
    finally:
        sc.close()
    calls = record["call_us"][1:]  # the first call builds or loads the graph
    improvement = sc.improvement
    return {**record, "rms_last_5s": arm.tracking_rms(record["t"], record["x"]),
            "call_median_us": float(np.median(calls)),
            "call_p99_us": float(np.percentile(calls, 99)),
            "improvements": 0 if improvement is None else sum(
                any(h["taken"]) for h in improvement.history),
            "C_hat": sc.C_hat[0].numpy(), "counts": dict(sc.counts)}


def _charts(out: Path, runs: dict) -> None:
    import torch

    import torchadp as ta
    from models import two_link_arm as arm

    for name, r in runs.items():
        logger = ta.TensorBoardLogger(out / "tb" / name)
        xd = arm.reference(torch.as_tensor(r["t"]))[0].numpy()
        for k, t in enumerate(r["t"]):
            e = r["x"][k, :2] - xd[k, :2]
            # the error in log10 (as torchadp's convergence charts): it spans four decades
            logger.log_metrics({"tracking/e_q1": float(e[0]), "tracking/e_q2": float(e[1]),
                                "tracking/log10_e_norm": float(np.log10(max(np.hypot(*e),
                                                                            1e-12))),
                                "control/u1": float(r["u"][k, 0]),
                                "control/u2": float(r["u"][k, 1])}, step=round(t / arm.DT))
        logger.flush()


def _figure(path: Path, runs: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import torch

    from models import two_link_arm as arm

    fig, axes = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    t = runs["learning"]["t"]
    xd = arm.reference(torch.as_tensor(t))[0].numpy()
    for j in range(2):
        axes[0].plot(t, xd[:, j], "k--", lw=1, label="reference" if j == 0 else None)
    for name, style in (("learning", "-"), ("baseline", ":")):
        r = runs[name]
        for j in range(2):
            axes[0].plot(r["t"], r["x"][:, j], style, label=f"q{j + 1}, {name}")
        e = np.linalg.norm(r["x"][:, :2] - xd[:, :2], axis=1)
        axes[1].semilogy(r["t"], e, style, label=name)
    axes[0].set_ylabel("joint angle, rad")
    axes[0].legend(ncol=3, fontsize=8)
    axes[1].set_ylabel("|q - q_d|, rad")
    axes[1].set_xlabel("t, s")
    axes[1].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.mujoco_arm",
                                description=__doc__.splitlines()[0])
    p.add_argument("--T", type=float, default=20.0, help="simulated seconds")
    p.add_argument("--eager", action="store_true", help="the eager sample, not the compiled one")
    p.add_argument("--out", type=Path, default=Path("runs/mujoco_arm"))
    p.add_argument("--no-figures", action="store_true")
    p.add_argument("--realtime", action="store_true",
                   help="each sample at its time on the wall clock, the searches not waited for "
                        "(as on a rig); default: the searches waited for, as fast as it goes")
    args = p.parse_args(argv)
    try:
        import mujoco  # noqa: F401
    except ImportError:
        print("error: this experiment needs MuJoCo: pip install 'torchadp[mujoco]'",
              file=sys.stderr)
        return 2
    import torch

    torch.set_num_threads(1)
    runs = {name: run(name == "learning", args.T, compile=not args.eager,
                      realtime=args.realtime) for name in ("learning", "baseline")}
    args.out.mkdir(parents=True, exist_ok=True)
    _charts(args.out, runs)
    if not args.no_figures:
        _figure(args.out / "arm.png", runs)
    learning, baseline = runs["learning"], runs["baseline"]
    print(f"two-link arm in MuJoCo, {args.T:g} s at 1 kHz, "
          f"{'eager' if args.eager else 'compiled'} controller")
    for name, r in runs.items():
        print(f"{name}: tracking rms over the last 5 s {r['rms_last_5s']:.3e} rad; controller "
              f"call median {r['call_median_us']:.1f} us, p99 {r['call_p99_us']:.1f} us; "
              f"improvements taken {r['improvements']}; reports {r['counts']}")
    print(f"learning / baseline tracking: {learning['rms_last_5s'] / baseline['rms_last_5s']:.2e}")
    print(f"written: {args.out / 'tb'}" + ("" if args.no_figures else f", {args.out / 'arm.png'}"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
