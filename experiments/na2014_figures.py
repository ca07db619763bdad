"""Figs. 1-7 of the paper's example, drawn by a process of their own (numpy and matplotlib only).

``python -m experiments.na2014`` starts this module (:class:`FigureProcess`)
before its loop, so that matplotlib's import and the drawing run on a second
core beside the loop and the summary, not after them (drawn after them, they
were a quarter of the main command's warm process). It reads two pickled messages on stdin,
the trajectory's arrays (:func:`draw_trajectory`, Figs. 1-6, drawn as soon as
they come) and then the policy-cost curve or None (:func:`draw_cost`, Fig. 7),
and writes the names of the files it made on stdout, as JSON. Nothing here
imports torch: this process starts in a tenth of a second.
"""

from __future__ import annotations

import contextlib
import json
import os
import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np

#: matplotlib's figure size and resolution for every figure
SIZE, DPI = (7, 4), 110


def _axes(out: Path, name: str, paths: list):
    # a Figure without pyplot (0.4 s to import), margins fixed for these 7 x 4 in axes (no
    # tight_layout: it draws each figure twice)
    from matplotlib.figure import Figure

    fig = Figure(figsize=SIZE)
    fig.subplots_adjust(left=0.1, right=0.98, bottom=0.12, top=0.87)
    paths.append(out / name)
    return fig, fig.subplots()


def draw_trajectory(data: dict, out: Path) -> list[Path]:
    """Figs. 1-6 of the paper for run 0 of ``data`` (:func:`experiments.na2014.figure_data`)."""
    t = data["t"]
    C, W, best = (np.asarray(data[key]) for key in ("C_true", "W_star", "W_best"))
    paths = []

    fig, ax = _axes(out, "fig1_identifier.png", paths)
    for i in range(C.shape[0]):
        for j in range(C.shape[1]):
            line, = ax.plot(t, data["C_hat"][:, i, j], label=f"C[{i},{j}]")
            ax.axhline(C[i, j], ls="--", lw=0.8, color=line.get_color())
    ax.set(title="Fig. 1: identifier weights C_hat (dashed: C)", xlabel="t [s]")
    ax.legend(ncol=3, fontsize=8)
    fig.savefig(paths[-1], dpi=DPI)

    fig, ax = _axes(out, "fig2_critic.png", paths)
    for i in range(W.shape[0]):
        line, = ax.plot(t, data["W_hat"][:, i], label=f"W{i + 1}")
        ax.axhline(best[i], ls="--", lw=0.9, color=line.get_color())
        ax.axhline(W[i], ls=":", lw=0.9, color=line.get_color())
    # a y-range on the learnt weights and W_best: the motion stays visible
    shown = np.concatenate([data["W_hat"].ravel(), best])
    shown = shown[np.isfinite(shown)]
    low, high = float(shown.min()), float(shown.max())
    pad = 0.1 * max(high - low, 0.05)
    ax.set_ylim(low - pad, high + pad)
    ax.set(title="Fig. 2: critic weights W_hat\n(dashed: W_best of policy_cost's starts; "
                 "dotted: the paper's W*)", xlabel="t [s]")
    ax.legend()
    fig.savefig(paths[-1], dpi=DPI)

    fig, ax = _axes(out, "fig3_excitation.png", paths)
    ax.semilogy(t, np.maximum(data["excitation_identifier"], 1e-16), label="lambda_min(P1)")
    ax.semilogy(t, np.maximum(data["excitation_critic"], 1e-16), label="lambda_min(P2)")
    ax.set(title="Fig. 3: excitation", xlabel="t [s]")
    ax.legend()
    fig.savefig(paths[-1], dpi=DPI)

    fig, ax = _axes(out, "fig4_tracking.png", paths)
    for i in range(data["x"].shape[-1]):
        line, = ax.plot(t, data["x"][:, i], label=f"x{i + 1}")
        ax.plot(t, data["xd"][:, i], "--", color=line.get_color(), label=f"x{i + 1}d")
    ax.set(title="Fig. 4: states and reference", xlabel="t [s]")
    ax.legend()
    fig.savefig(paths[-1], dpi=DPI)

    for number, name, key, title in ((5, "error", "e", "tracking error e = x - xd"),
                                     (6, "control", "u", "control u")):
        fig, ax = _axes(out, f"fig{number}_{name}.png", paths)
        signal = data[key]
        for i in range(signal.shape[-1]):
            ax.plot(t, signal[:, i], label=f"{key}{i + 1}" if signal.shape[-1] > 1 else key)
        ax.set(title=f"Fig. {number}: {title}", xlabel="t [s]")
        ax.legend()
        fig.savefig(paths[-1], dpi=DPI)
    return paths


def draw_cost(cost: dict, data: dict, out: Path) -> list[Path]:
    """Fig. 7: ``cost``'s ``J(W_hat(t))`` (the summary's ``critic_regret_curve``) for run 0."""
    paths = []
    fig, ax = _axes(out, "fig7_policy_cost.png", paths)
    J = [np.nan if j is None else j for j in cost["J"]]  # None: not admissible, a gap
    ax.plot(cost["t"], J, "o-", ms=3, label="J(W_hat(t))")
    ax.axhline(data["J_best"], ls="--", color="k", lw=0.9, label="J(W_best)")
    ax.axhline(data["J_W0"], ls=":", color="grey", lw=0.9, label="J(W(0))")
    ax.set(title="Fig. 7: cost of the critic's policy while it learns\n(run 0; gaps: not "
                 "admissible)", xlabel="t [s]", ylabel="J")
    ax.legend()
    fig.savefig(paths[-1], dpi=DPI)
    return paths


class FigureProcess:
    """This module as a second process, drawing into ``out`` what it is sent.

    Start it early; :meth:`send` the trajectory's arrays, then the cost curve
    (or None), then :meth:`wait` for the files. :meth:`stop` ends it unused.
    Its errors go to this process's stderr; :meth:`wait` raises
    ``RuntimeError`` if it failed.
    """

    def __init__(self, out: Path):
        self.process = subprocess.Popen(
            [sys.executable, "-m", __name__, str(out)], stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            start_new_session=True,  # a Ctrl-C is this process's to handle: stop() ends it
            # this process's import path: the experiments may be found by a path set here
            env={**os.environ, "PYTHONPATH": os.pathsep.join(p for p in sys.path if p)})

    def send(self, message) -> None:
        with contextlib.suppress(BrokenPipeError):  # it has ended: wait() says how
            pickle.dump(message, self.process.stdin, protocol=pickle.HIGHEST_PROTOCOL)
            self.process.stdin.flush()

    def wait(self) -> list[Path]:
        with contextlib.suppress(BrokenPipeError):
            self.process.stdin.close()
        written = self.process.stdout.read()
        if self.process.wait() != 0:
            raise RuntimeError(f"the figures' process failed (exit status "
                               f"{self.process.returncode}); its error is above")
        return [Path(p) for p in json.loads(written)]

    def stop(self) -> None:
        if self.process.poll() is None:
            self.process.kill()
        self.process.wait()
        for pipe in (self.process.stdin, self.process.stdout):
            with contextlib.suppress(BrokenPipeError):  # what it was sent and did not read
                pipe.close()


def main(out: str) -> int:
    import importlib

    importlib.import_module("matplotlib.figure")  # while the data is on its way

    messages = sys.stdin.buffer
    try:
        data = pickle.load(messages)
    except EOFError:  # nothing sent: the run ended before its trajectory
        return 0
    paths = draw_trajectory(data, Path(out))
    try:
        cost = pickle.load(messages)
    except EOFError:
        cost = None
    if cost is not None:
        paths += draw_cost(cost, data, Path(out))
    sys.stdout.write(json.dumps([str(p) for p in paths]))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
