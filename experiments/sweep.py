"""Sweeps of an experiment's gains, bases and seeds on Ray Tune, on one machine or a cluster.

    python -m experiments.sweep generic_bases --space experiments/spaces/generic_bases.toml \\
        --out runs/sweep-generic                         # the generic-bases table, every core
    python -m experiments.sweep na2014 --space experiments/spaces/na2014-gains.toml \\
        --scheduler asha --grace-period 7 --out runs/sweep-gains   # hopeless ones stopped
    python -m experiments.sweep na2014 --space FILE.toml --address HEAD:6379 --out /shared/sw
    python -m experiments.sweep na2014 --space FILE.toml --out runs/sweep-gains --resume

``EXPERIMENT`` is one of :data:`EXPERIMENTS`; each trial is one call of its
``trial`` (:mod:`experiments._trial`: the experiment's own run, its seeds as
one batch), in a Ray worker with ``--cpus-per-trial`` cores and as many torch
threads. The space file is :mod:`experiments.space`'s. Trials report their
figures about once a simulated second, so ``--scheduler asha`` (asynchronous
successive halving over simulated time, from ``--grace-period`` s) can stop
the ones behind; a trial that diverges ends there and ranks last
(``diverged`` true). The trials are ranked by ``--metric`` (``--mode``),
defaulting to the space file's, then to the experiment's
(:data:`DEFAULT_METRICS`).

With no ``--address``, Ray starts on this machine with every core; with one,
the command joins that cluster (``ray start --head`` on one machine, ``ray
start --address=HEAD:6379`` on the others, each with this project installed
and the cluster's token named by ``RAY_AUTH_TOKEN_PATH``: ``docs/sweeps.md``).
``OUT`` must then be a path every node sees (a shared file system): the trials
write their TensorBoard events there.

Writes under ``OUT``: ``trials.csv`` and ``trials.json`` (every trial's
parameters, figures and status; ``node_id``, ``pid``, ``retries``),
``best.json`` (printed too), ``tb/<trial>`` (each trial's TensorBoard run:
``tensorboard --logdir OUT/tb`` compares them side by side),
``<metric>_by_parameter.png`` and ``ray/`` (Tune's state: ``--resume`` goes on
from it after an interruption, rerunning only the trials that had not ended).
A worker that dies has its trial retried (``--max-failures`` times). Exit
status 2, with nothing written, for a bad space file or option or an address
where no cluster answers; 130 when interrupted (resume with ``--resume``).
"""

from __future__ import annotations

import argparse
import csv
import importlib
import json
import math
import socket
import sys
import time
from pathlib import Path

from . import space as spaces
from ._cli import Parser, optional_figure, remove_new, save_figure
from ._trial import finite_number
from .space import RANK

EXPERIMENTS = ("na2014", "generic_bases", "scaling", "compare_laws")
#: the figure a sweep of each experiment ranks by unless told
DEFAULT_METRICS = {"na2014": ("e_rms_last_5s", "min"), "generic_bases": ("heldout_rel_err", "min"),
                   "scaling": ("c_rel_err", "min"), "compare_laws": ("cost_median", "min")}
NAME = "sweep"  # Tune's experiment under OUT/ray


def build_parser() -> argparse.ArgumentParser:
    p = Parser(prog="python -m experiments.sweep", description=__doc__.split("\n")[0],
               formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("experiment", choices=EXPERIMENTS, help="the experiment whose trials run")
    p.add_argument("--space", required=True, help="the search space (a TOML file)")
    p.add_argument("--num-samples", type=int, default=1,
                   help="samples of the space (each runs every grid point)")
    p.add_argument("--scheduler", choices=("fifo", "asha"), default="fifo",
                   help="fifo: every trial to its end; asha: successive halving")
    p.add_argument("--metric", default=None,
                   help="the figure trials are ranked by; None: the space file's, else the "
                        "experiment's (" + ", ".join(f"{k} {v[0]}" for k, v in
                                                     DEFAULT_METRICS.items()) + ")")
    p.add_argument("--mode", choices=("min", "max"), default=None,
                   help="its better direction; None: the space file's, else min")
    p.add_argument("--grace-period", type=float, default=2.0,
                   help="asha: simulated seconds every trial runs before it can be stopped")
    p.add_argument("--reduction-factor", type=float, default=3.0,
                   help="asha: 1 / the share of trials kept at each rung")
    p.add_argument("--address", default=None, metavar="HOST:PORT",
                   help="a running Ray cluster's head, or 'auto' (default: start Ray on this "
                        "machine)")
    p.add_argument("--cpus-per-trial", type=int, default=1, help="cores (and threads) per trial")
    p.add_argument("--max-failures", type=int, default=2,
                   help="retries of a trial whose worker dies")
    p.add_argument("--resume", action="store_true",
                   help="go on with the interrupted sweep in --out")
    p.add_argument("--out", default="runs/sweep", help="output directory")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figure")
    return p


class Failure(Exception):
    """A sweep that cannot start: exit status 2, its message on stderr."""


def check_address(address: str) -> None:
    """A TCP connection to ``HOST:PORT`` (Ray's GCS, or ``ray://HOST:PORT``, its client
    server), so a wrong address fails in seconds; ``auto`` (the cluster this machine is part
    of) is left to Ray."""
    if address == "auto":
        return
    host, sep, port = address.removeprefix("ray://").rpartition(":")
    if not sep or not host or not port.isdigit():
        raise Failure(f"--address must be HOST:PORT (a Ray head, e.g. 10.0.0.1:6379), "
                      f"got {address!r}")
    try:
        socket.create_connection((host, int(port)), timeout=5).close()
    except OSError as err:
        raise Failure(f"--address {address}: no Ray cluster answers there ({err})") from None


def best(rows: list, mode: str):
    """The row of the best rank among the trials that ran to their end (a finite one), or None.

    A trial the scheduler stopped has figures of part of its run: it does not compete.
    """
    ranked_rows = [r for r in rows if r["status"] == "done" and finite_number(r.get(RANK))]
    if not ranked_rows:
        return None
    return (min if mode == "min" else max)(ranked_rows, key=lambda r: r[RANK])


def _cell(value):
    if isinstance(value, (list, dict)):
        return json.dumps(value)
    return "" if value is None else value


def _json_safe(value):
    if isinstance(value, float) and not math.isfinite(value):
        return None  # JSON has no inf: a diverged trial's rank
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_json_safe(v) for v in value]
    return value


def write(rows: list, out: Path, space: spaces.Space, metric: str, mode: str) -> dict | None:
    """``trials.csv``, ``trials.json`` and ``best.json``; returns the best row (or None)."""
    columns = list(dict.fromkeys(k for r in rows for k in r))
    with open(out / "trials.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, columns)
        writer.writeheader()
        writer.writerows({k: _cell(r.get(k)) for k in columns} for r in rows)
    (out / "trials.json").write_text(json.dumps(_json_safe(rows), indent=2))
    top = best(rows, mode)
    if top is not None:
        params = {k: top[k] for k in [*space.fixed, *space.swept()] if k in top}
        (out / "best.json").write_text(json.dumps(_json_safe(
            {"trial": top["trial"], "metric": metric, "mode": mode, "value": top[RANK],
             "config": params, "figures": {k: v for k, v in top.items() if k not in params}}),
            indent=2))
    return top


def figure(rows: list, out: Path, space: spaces.Space, metric: str) -> Path:
    """The metric against each swept parameter: trials that ran to their end as dots, those
    stopped early hollow at their last report, diverged ones (or without the metric) as
    crosses on the top edge."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = space.swept()
    fig, axes = plt.subplots(1, len(names), figsize=(4.2 * len(names), 3.6), squeeze=False)
    done = [r[metric] for r in rows if r["status"] == "done" and not r.get("diverged")
            and finite_number(r.get(metric))]
    top = 1.1 * max(done) if done else 1.0
    for ax, name in zip(axes[0], names):
        xs = [r.get(name) for r in rows]
        numeric = all(finite_number(x) for x in xs)
        labels = None if numeric else sorted({json.dumps(x) for x in xs})
        for x, r in zip(xs, rows):
            x = x if numeric else labels.index(json.dumps(x))
            v = r.get(metric)
            if r.get("diverged") or not finite_number(v):
                ax.plot(x, top, "x", color="C3")
            elif r["status"] == "done":
                ax.plot(x, v, "o", color="C0")
            else:
                ax.plot(x, v, "o", mfc="none", color="C7")
        if numeric and min(xs) > 0 and max(xs) / min(xs) >= 10:
            ax.set_xscale("log")
        if labels is not None:
            ax.set_xticks(range(len(labels)), labels, rotation=45, ha="right")
        if done and min(done) > 0 and top / min(done) >= 100:
            ax.set_yscale("log")
        ax.set(xlabel=name, ylabel=metric)
    fig.suptitle(f"{metric} by parameter (hollow: stopped early, at its last report; "
                 f"x: diverged or none)")
    return save_figure(fig, out / f"{metric}_by_parameter.png", dpi=100)


def _interrupted(parser) -> int:
    sys.stderr.write(f"{parser.prog}: interrupted; go on with the same command and --resume\n")
    return 130


def main(argv=None, callbacks=()) -> int:
    """The command; ``callbacks``: more :class:`ray.tune.Callback` objects for the driver."""
    parser = build_parser()
    args = parser.parse_args(argv)
    out = Path(args.out)
    module = importlib.import_module(f"experiments.{args.experiment}")
    try:
        for flag, value, low in (("--num-samples", args.num_samples, 1),
                                 ("--cpus-per-trial", args.cpus_per_trial, 1),
                                 ("--max-failures", args.max_failures, 0)):
            if value < low:
                raise Failure(f"{flag} must be an integer >= {low}, got {value}")
        for flag, value, low in (("--grace-period", args.grace_period, 0.0),
                                 ("--reduction-factor", args.reduction_factor, 1.0)):
            if not (math.isfinite(value) and value > low):
                raise Failure(f"{flag} must be a finite number > {low:g}, got {value}")
        space = spaces.load(args.space, args.experiment, module)
        metric = args.metric or space.metric or DEFAULT_METRICS[args.experiment][0]
        mode = args.mode or space.mode or DEFAULT_METRICS[args.experiment][1]
        state = out / "ray" / NAME
        if args.resume and not state.is_dir():
            raise Failure(f"--resume: {out} holds no sweep to resume")
        if not args.resume and state.exists():
            raise Failure(f"--out {out} holds a sweep already: --resume to go on with it, or "
                          f"another --out")
        try:
            from . import _ray_tune
        except ImportError:
            raise Failure("Ray Tune is not installed: pip install -e '.[sweep]'") from None
        if args.address is not None:
            check_address(args.address)
    except (Failure, spaces.SpaceError) as err:
        parser.error(str(err))
    before = set(out.rglob("*")) if out.exists() else None
    out.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    try:
        rows = _ray_tune.run(
            args.experiment, space, out, metric=metric, mode=mode, num_samples=args.num_samples,
            scheduler=args.scheduler, grace_period=args.grace_period,
            reduction_factor=args.reduction_factor, address=args.address,
            cpus_per_trial=args.cpus_per_trial, max_failures=args.max_failures,
            resume=args.resume, callbacks=callbacks, name=NAME)
    except ConnectionError as err:  # the address answered but is no Ray cluster
        remove_new(out, before)
        parser.error(f"--address {args.address}: {err}")
    except KeyboardInterrupt:  # a second Ctrl-C: Tune's state is saved all the same
        return _interrupted(parser)
    wall = time.perf_counter() - started
    top = write(rows, out, space, metric, mode)
    count = {key: sum(r["status"] == key for r in rows)
             for key in ("done", "stopped", "error", "interrupted")}
    print(f"{len(rows)} trials in {wall:.1f} s: {count['done']} ran to their end, "
          f"{count['stopped']} stopped early, {sum(bool(r.get('diverged')) for r in rows)} "
          f"diverged, {count['error']} failed" + (f", {count['interrupted']} not ended"
                                                 if count["interrupted"] else ""))
    if count["interrupted"]:
        return _interrupted(parser)
    if top is None:
        print(f"no trial has a finite {metric}")
    else:
        print(f"best {metric} ({mode}): {top[RANK]:.6g} in {top['trial']}: " + json.dumps(
            {k: top[k] for k in space.swept() if k in top}))
    written = "" if args.no_figures or not rows else optional_figure(figure, rows, out, space,
                                                                     metric)
    print(f"wrote {out / 'trials.csv'}, {out / 'trials.json'}"
          + (f", {out / 'best.json'}" if top else "") + f", {out / 'tb'}{written}")
    return 1 if count["error"] else 0


if __name__ == "__main__":
    sys.exit(main())
