"""The ways the critic can learn, head to head: the paper's law, probing, off-trajectory samples,
policy improvement.

    python -m experiments.critics --out runs/critics                 # every part
    python -m experiments.critics --parts paper --batch 32 --out runs/critics-paper

Three parts, each a table row per way the critic learns:

* ``paper``: plant (42), ``--batch`` seeds in one batch from ``x(0) = 0`` and from
  ``--x0-box 0.5``, noise-free and with noise, 20 s (``experiments.na2014``):
  the law as printed (``--critic law``: ``Gamma2 = 0.2``, gated at 0.05),
  probing and a projection box (``--scenario probing``: clean measurements,
  so no noise column), the law with off-trajectory samples (``--critic law
  --off-trajectory 16``), and policy improvement (the default). Judged by the
  regret of ``models.na2014.policy_cost`` (median and worst), and how many
  runs end admissible.
* ``vl``: the Vamvoudakis-Lewis regulator (``experiments.vl2010``, exact ``W*``):
  the law with their probing, the law with off-trajectory samples and no
  probing, policy improvement without probing. ``w_rel_err`` and the time to
  1% of ``W*``.
* ``linear``: the scaling experiment's plants, n = 3, 8, 16, 32
  (``experiments.scaling``): the law with probing (its defaults, 60 s), the
  law with off-trajectory samples and no probing (``dt = 1e-2``; gate 1e-2,
  ``Gamma2`` 1e3, 3e4 at n = 32), policy improvement (30 s, with the
  scaling's probing for the identifier). The regret of the policy's cost
  against the Riccati cost, ``w_rel_err``, the time to 1% regret.

Every row has its wall time. Prints markdown tables and writes ``OUT/summary.json``.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import torch

import torchadp as ta
from experiments import na2014, scaling, vl2010

PAPER_WAYS = {  # name -> the experiment's flags
    "law as printed": ["--critic", "law"],
    "probing + projection": ["--scenario", "probing"],
    "law + off-trajectory (16)": ["--critic", "law", "--off-trajectory", "16"],
    "policy improvement": [],
}
VL_WAYS = {
    "law + their probing": {},
    "law + off-trajectory (16, spread 2), no probing": {"off_trajectory": 16,
                                                        "off_spread": 2.0,
                                                        "probe_amplitude": 0.0},
    "policy improvement, no probing": {"critic": "improvement", "probe_amplitude": 0.0},
}
SIZES = (3, 8, 16, 32)


def linear_ways(n: int) -> dict:
    off = {"probe": 0.0, "dt": 1e-2, "off_trajectory": 32, "critic_gate": 1e-2, "T": 60.0,
           "gamma2": 3e4 if n >= 32 else 1e3}
    return {"law + probing": {}, "law + off-trajectory (32), no probing": off,
            "policy improvement": {"critic": "improvement", "T": 30.0}}


def _spread(values) -> str:
    v = torch.tensor([math.inf if x is None else x for x in values], dtype=torch.float64)
    return f"{v.median():.3g} / {v.max():.3g}"


def paper(batch: int) -> list[dict]:
    rows = []
    for box in (None, 0.5):
        for scenario in ("noise-free", "noise"):
            for way, flags in PAPER_WAYS.items():
                if "--scenario" in flags and scenario == "noise":
                    continue  # probing is its own, clean, scenario
                cli = ["--scenario", scenario, "--batch", str(batch), *flags]
                cli += [] if box is None else ["--x0-box", str(box)]
                settings, _, tr, wall = na2014.run_flags(cli, guard=ta.FaultGuard(on_fault="mask"))
                judged = na2014.critic_cost(tr.W_hat[-1])
                rows.append({"way": way, "x0": "0" if box is None else f"box {box}",
                             "scenario": settings["scenario"],
                             "regret": judged["critic_regret"],
                             "admissible": sum(judged["critic_admissible"]),
                             "masked": len(tr.extra["masked"]), "batch": batch, "wall_s": wall})
                r = rows[-1]
                print(f"| {way} | {r['x0']} | {r['scenario']} | {_spread(r['regret'])} | "
                      f"{r['admissible']}/{batch} | {wall:.1f} s |", flush=True)
    return rows


def vl() -> list[dict]:
    rows = []
    for way, changes in VL_WAYS.items():
        settings = {**vl2010.DEFAULTS, **changes}
        started = time.perf_counter()
        summary = vl2010.summarize(vl2010.run(settings), settings)
        wall = time.perf_counter() - started
        rows.append({"way": way, "w_rel_err": summary["w_rel_err_final"],
                     "t_w_1pct_s": summary["t_w_1pct_s"], "W_hat": summary["W_hat"],
                     "wall_s": wall})
        t = summary["t_w_1pct_s"]
        print(f"| {way} | {summary['w_rel_err_final']:.2e} | "
              f"{'never' if t is None else f'{t:.3f} s'} | "
              f"{[round(w, 4) for w in summary['W_hat']]} | {wall:.1f} s |", flush=True)
    return rows


def linear(sizes) -> list[dict]:
    rows = []
    for n in sizes:
        for way, changes in linear_ways(n).items():
            settings = {**scaling.DEFAULTS, **changes}
            started = time.perf_counter()
            row = scaling.row(n, settings)
            wall = time.perf_counter() - started
            rows.append({"way": way, **row, "wall_s": wall, "T": settings["T"]})
            t = row["t_regret_1e_2_s"]
            print(f"| {n} | {way} | {row['regret']:.2e} | {row['w_rel_err']:.2e} | "
                  f"{'never' if t is None else f'{t:.1f} s'} | {wall:.0f} s |", flush=True)
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.critics",
                                description=__doc__.split("\n")[0])
    p.add_argument("--parts", nargs="+", choices=("paper", "vl", "linear"),
                   default=["paper", "vl", "linear"])
    p.add_argument("--batch", type=int, default=32, help="seeds of the paper's rows")
    p.add_argument("--sizes", type=int, nargs="+", default=list(SIZES),
                   help="state dimensions of the linear rows")
    p.add_argument("--out", default="runs/critics")
    args = p.parse_args(argv)
    if args.batch < 1 or any(n < 1 for n in args.sizes):
        p.error("--batch and --sizes must be >= 1")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    summary = {}
    if "paper" in args.parts:
        print("| plant (42) | x(0) | scenario | regret median / worst | admissible | wall |\n"
              "|---|---|---|---|---|---|")
        summary["paper"] = paper(args.batch)
    if "vl" in args.parts:
        print("| Vamvoudakis-Lewis | w_rel_err at 10 s | 1% of W* | W_hat | wall |\n"
              "|---|---|---|---|---|")
        summary["vl"] = vl()
    if "linear" in args.parts:
        print("| n | linear | regret | w_rel_err | regret below 1% | wall |\n"
              "|---|---|---|---|---|---|")
        summary["linear"] = linear(args.sizes)
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
