"""The paper's plant with the critic learnt by policy improvement, judged against two truths.

    python -m experiments.critic_improvement --batch 32 --out runs/critic_improvement

For each of the four settings (noise-free and noise, from ``x(0) = 0`` and from
``--x0-box 0.5``) it runs ``experiments.na2014`` with ``--critic improvement``
(no probing, no projection) and ``B`` seeds in one batch, then judges every
run's final ``W_hat`` by

* the regret against the best policy **for the improvement's own start
  distribution** (:meth:`ModelPolicyImprovement.starts` at the run's last
  improvement, on the *true* plant (42), RK4 at ``--truth-dt``): what the
  online machinery loses against the same optimisation with the truth;
* the regret against ``models.na2014.W_BEST``, the best policy for
  ``policy_cost``'s 64 starts (the project's fixed judge).

Prints a table (median and worst over the runs) and writes ``OUT/summary.json``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

import torchadp as ta
from experiments import na2014 as experiment
from models import na2014 as model
from torchadp.improvement import bfgs, closed_loop_cost

SETTINGS = (("noise-free", None), ("noise-free", 0.5), ("noise", None), ("noise", 0.5))


def true_cost(improvement, W, t, scale, dt):
    """The cost on the true plant (42) of ``W (B, l)`` for each run's own start distribution."""
    B = W.shape[0]
    A, B_ = (torch.tensor(v, dtype=W.dtype) for v in (model.A, model.B))
    ident = ta.Identifier(A, B_, model.regressor().to(W.dtype), k=1e-3, C0=model.C_TRUE,
                          batch_size=B)
    critic = ta.Critic(model.critic_basis().to(W.dtype), B_, model.Q, model.R, batch_size=B)
    controller = ta.TrackingController(ident, critic)
    # each run's starts at its own time and scale
    e0 = improvement.starts(2, 0.0, scale)[0]
    t0 = torch.stack([improvement.starts(2, t[b], scale[b:b + 1])[1] for b in range(B)])
    return closed_loop_cost(model.dynamics, controller, W, ident.C_hat, e0, t0,
                            model.reference, improvement.horizon, dt, improvement.decay)[0]


def judge(loop, tr, truth_dt, iterations):
    """Per run: both regrets and the policy's admissibility (see the module docstring)."""
    improvement = loop.improvement
    W = tr.W_hat[-1].detach().to(torch.float64)
    last = {}
    for h in improvement.history:
        for b, ready in enumerate(h["ready"]):
            if ready:
                last[b] = h["t"]
    B = W.shape[0]
    t = [last.get(b, 0.0) for b in range(B)]
    scale = loop.error_scale.detach().to(torch.float64)
    J = true_cost(improvement, W, t, scale, truth_dt)
    W_best, J_best, _, converged, _ = bfgs(
        lambda w, rows: true_cost(improvement, w, [t[r] for r in rows.tolist()], scale[rows],
                                  truth_dt), W, iterations, tol=1e-9)
    own = ((J - J_best) / J_best).tolist()
    judged = experiment.critic_cost(W)
    return {"regret_own": own, "regret_policy_cost": judged["critic_regret"],
            "admissible": judged["critic_admissible"], "W_hat": W.tolist(),
            "W_best_own": W_best.tolist(), "truth_converged": converged.tolist(),
            "last_improvement_s": t}


def _summary(values):
    v = torch.tensor([float("inf") if x is None else x for x in values], dtype=torch.float64)
    return {"median": float(v.median()), "worst": float(v.max())}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.critic_improvement",
                                description=__doc__.split("\n")[0])
    p.add_argument("--batch", type=int, default=32, help="seeds per setting, in one batch")
    p.add_argument("--T", type=float, default=20.0, help="horizon of each run, s")
    p.add_argument("--truth-dt", type=float, default=0.02,
                   help="RK4 step of the truths' rollouts, s")
    p.add_argument("--truth-iterations", type=int, default=30,
                   help="BFGS iterations of the truth's own-distribution optimum")
    p.add_argument("--out", default="runs/critic_improvement")
    args = p.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for scenario, box in SETTINGS:
        cli = ["--scenario", scenario, "--batch", str(args.batch), "--T", str(args.T)]
        cli += [] if box is None else ["--x0-box", str(box)]
        settings, loop, tr, wall = experiment.run_flags(cli, guard=ta.FaultGuard(on_fault="mask"))
        row = {"scenario": scenario, "x0_box": box, "batch": args.batch, "wall_s": wall,
               "improvement_s": tr.extra.get("improvement_s", 0.0),
               "masked": sorted(tr.extra["masked"]),
               "e_rms_last_5s_worst": float(ta.metrics.rms_last(tr.t, tr.e, 5.0).max()),
               **judge(loop, tr, args.truth_dt, args.truth_iterations)}
        rows.append(row)
        own, judged = _summary(row["regret_own"]), _summary(row["regret_policy_cost"])
        print(f"{scenario:10s} x0 {'0' if box is None else f'box {box}':8s} "
              f"regret (own starts) {own['median']:.2e} / {own['worst']:.2e}  "
              f"(policy_cost) {judged['median']:.4f} / {judged['worst']:.4f}  "
              f"admissible {sum(row['admissible'])}/{args.batch}  masked {len(row['masked'])}  "
              f"e_rms {row['e_rms_last_5s_worst']:.1e}  improvement {row['improvement_s']:.1f} s "
              f"of {wall:.1f} s", flush=True)
    (out / "summary.json").write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
