"""Figs. 1-7 of the paper's example, drawn by a process of their own (numpy and matplotlib only).

``python -m experiments.na2014`` starts this module (:class:`FigureProcess`)
before its loop, so that matplotlib's import and the drawing run on a second
core beside the loop and the summary, not after them (drawn after them, they
were a quarter of the main command's warm process). It reads two pickled messages on stdin,
the trajectory's arrays (:func:`draw_trajectory`, Figs. 1-6, drawn as soon as
they come) and then the policy-cost curve or None (:func:`draw_cost`, Fig. 7),
and writes the names of the files it made on stdout, as JSON. Nothing here
imports torch: this process starts in a tenth of a second. Where the system
forks (not Windows), Figs. 2 and 4-6 (:data:`FORKED`) are drawn by a fork of
this process, matplotlib imported already, beside Figs. 1, 3 and 7 here: the
seven took 0.75 s one after the other, 0.44 s so, on this project's 2-core
machine.
"""

from __future__ import annotations

import contextlib
import json
import os
import pickle
import signal
import subprocess
import sys
import traceback
from pathlib import Path

import numpy as np

from ._cli import exit_process, imports_frozen

#: matplotlib's figure size and resolution for every figure
SIZE, DPI = (7, 4), 110
#: the PNG writer's options: zlib's fastest level (at PIL's default, 6, the seven figures'
#: encoding took 109 ms here against 77 ms, for files 14 to 25% smaller; the same pixels)
PNG = {"compress_level": 1}


def _axes(out: Path, name: str):
    # a Figure without pyplot (0.4 s to import), margins fixed for these 7 x 4 in axes (no
    # tight_layout: it draws each figure twice)
    from matplotlib.figure import Figure

    fig = Figure(figsize=SIZE)
    fig.subplots_adjust(left=0.1, right=0.98, bottom=0.12, top=0.87)
    return fig, fig.subplots(), out / name


def _save(fig, ax, path: Path, title: str, **legend) -> Path:
    ax.set(title=title, xlabel="t [s]")
    ax.legend(**legend)
    fig.savefig(path, dpi=DPI, pil_kwargs=PNG)
    return path


def _identifier(data: dict, out: Path) -> Path:
    fig, ax, path = _axes(out, "fig1_identifier.png")
    C = np.asarray(data["C_true"])
    for i in range(C.shape[0]):
        for j in range(C.shape[1]):
            line, = ax.plot(data["t"], data["C_hat"][:, i, j], label=f"C[{i},{j}]")
            ax.axhline(C[i, j], ls="--", lw=0.8, color=line.get_color())
    return _save(fig, ax, path, "Fig. 1: identifier weights C_hat (dashed: C)", ncol=3,
                 fontsize=8)


def _critic(data: dict, out: Path) -> Path:
    fig, ax, path = _axes(out, "fig2_critic.png")
    W, best = np.asarray(data["W_star"]), np.asarray(data["W_best"])
    for i in range(W.shape[0]):
        line, = ax.plot(data["t"], data["W_hat"][:, i], label=f"W{i + 1}")
        ax.axhline(best[i], ls="--", lw=0.9, color=line.get_color())
        ax.axhline(W[i], ls=":", lw=0.9, color=line.get_color())
    # a y-range on the learnt weights and W_best: the motion stays visible
    shown = np.concatenate([data["W_hat"].ravel(), best])
    shown = shown[np.isfinite(shown)]
    low, high = float(shown.min()), float(shown.max())
    pad = 0.1 * max(high - low, 0.05)
    ax.set_ylim(low - pad, high + pad)
    return _save(fig, ax, path, "Fig. 2: critic weights W_hat\n(dashed: W_best of "
                                "policy_cost's starts; dotted: the paper's W*)")


def _excitation(data: dict, out: Path) -> Path:
    fig, ax, path = _axes(out, "fig3_excitation.png")
    for key, label in (("excitation_identifier", "lambda_min(P1)"),
                       ("excitation_critic", "lambda_min(P2)")):
        ax.semilogy(data["t"], np.maximum(data[key], 1e-16), label=label)
    return _save(fig, ax, path, "Fig. 3: excitation")


def _tracking(data: dict, out: Path) -> Path:
    fig, ax, path = _axes(out, "fig4_tracking.png")
    for i in range(data["x"].shape[-1]):
        line, = ax.plot(data["t"], data["x"][:, i], label=f"x{i + 1}")
        ax.plot(data["t"], data["xd"][:, i], "--", color=line.get_color(), label=f"x{i + 1}d")
    return _save(fig, ax, path, "Fig. 4: states and reference")


def _signal(number: int, name: str, key: str, title: str):
    def draw(data: dict, out: Path) -> Path:
        fig, ax, path = _axes(out, f"fig{number}_{name}.png")
        signal = data[key]
        for i in range(signal.shape[-1]):
            ax.plot(data["t"], signal[:, i],
                    label=f"{key}{i + 1}" if signal.shape[-1] > 1 else key)
        return _save(fig, ax, path, f"Fig. {number}: {title}")
    return draw


#: Figs. 1-6, each ``draw(data, out) -> path``
TRAJECTORY_FIGURES = (_identifier, _critic, _excitation, _tracking,
                      _signal(5, "error", "e", "tracking error e = x - xd"),
                      _signal(6, "control", "u", "control u"))
#: the figures a fork draws: half the drawing (CPU seconds on this project's machine: Figs. 1,
#: 3 and 7 0.14, 0.16-0.22 and 0.10 here; Figs. 2, 4, 5 and 6 0.14, 0.12, 0.10 and 0.08 there)
FORKED = (2, 4, 5, 6)


def draw_trajectory(data: dict, out: Path, figures=TRAJECTORY_FIGURES) -> list[Path]:
    """Figs. 1-6 of the paper (or those of ``figures``) for run 0 of ``data``
    (:func:`experiments.na2014.figure_data`)."""
    return [draw(data, out) for draw in figures]


def draw_cost(cost: dict, data: dict, out: Path) -> list[Path]:
    """Fig. 7: ``cost``'s ``J(W_hat(t))`` (the summary's ``critic_regret_curve``) for run 0."""
    fig, ax, path = _axes(out, "fig7_policy_cost.png")
    J = [np.nan if j is None else j for j in cost["J"]]  # None: not admissible, a gap
    ax.plot(cost["t"], J, "o-", ms=3, label="J(W_hat(t))")
    ax.axhline(data["J_best"], ls="--", color="k", lw=0.9, label="J(W_best)")
    ax.axhline(data["J_W0"], ls=":", color="grey", lw=0.9, label="J(W(0))")
    ax.set(title="Fig. 7: cost of the critic's policy while it learns\n(run 0; gaps: not "
                 "admissible)", xlabel="t [s]", ylabel="J")
    ax.legend()
    fig.savefig(path, dpi=DPI, pil_kwargs=PNG)
    return [path]


class FigureProcess:
    """This module as a second process, drawing what it is sent.

    Start it early; :meth:`send` ``(out, data)``, the folder for the files and
    the trajectory's arrays, then the cost curve (or None), then :meth:`wait`
    for the files. :meth:`stop` ends it unused; so does the end of this
    process (it reads the end of its input). Its errors go to this process's
    stderr; :meth:`wait` raises ``RuntimeError`` if it failed.
    """

    def __init__(self):
        self.process = subprocess.Popen(
            [sys.executable, "-m", __name__], stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            start_new_session=True,  # a Ctrl-C is this process's to handle: stop() ends it
            # this process's import path: the experiments may be found by a path set here;
            # no BLAS threads (a plot gains nothing from them, and it forks)
            env={**os.environ, "PYTHONPATH": os.pathsep.join(p for p in sys.path if p),
                 **dict.fromkeys(("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS",
                                  "MKL_NUM_THREADS"), "1")})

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
            if hasattr(os, "killpg"):  # its fork too: they are a process group of their own
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(self.process.pid, signal.SIGKILL)
            else:
                self.process.kill()
        self.process.wait()
        for pipe in (self.process.stdin, self.process.stdout):
            with contextlib.suppress(BrokenPipeError):  # what it was sent and did not read
                pipe.close()


class _Fork:
    """``draw() -> paths`` in a fork of this process, on the other core; :meth:`paths` waits.

    ``what`` names what it draws, for its error.
    """

    def __init__(self, draw, what: str):
        self.what, (self.pipe, write) = what, os.pipe()
        self.pid = os.fork()
        if self.pid == 0:  # the fork: its files' names to the pipe, then gone, nothing flushed
            code = 1
            try:
                os.close(self.pipe)
                with os.fdopen(write, "w") as pipe:
                    pipe.write(json.dumps([str(p) for p in draw()]))
                code = 0
            except BaseException:
                traceback.print_exc()
                sys.stderr.flush()
            finally:
                os._exit(code)
        os.close(write)

    def paths(self) -> list[Path]:
        """Its files; ``RuntimeError`` if it failed (its error is on stderr)."""
        with os.fdopen(self.pipe) as pipe:
            written = pipe.read()
        code = os.waitstatus_to_exitcode(os.waitpid(self.pid, 0)[1])
        if code != 0:
            raise RuntimeError(f"drawing {self.what} failed (exit status {code})")
        return [Path(p) for p in json.loads(written)]

    def end(self) -> None:
        """Stop it, unfinished."""
        with contextlib.suppress(ProcessLookupError):
            os.kill(self.pid, signal.SIGKILL)
        os.waitpid(self.pid, 0)
        os.close(self.pipe)


def main() -> int:
    import importlib

    with imports_frozen():  # and frozen before the fork: its pages stay shared
        importlib.import_module("matplotlib.figure")  # while the data is on its way

    messages = sys.stdin.buffer
    try:
        out, data = pickle.load(messages)
    except EOFError:  # nothing sent: the run ended before its trajectory
        return 0
    out = Path(out)
    here, there = TRAJECTORY_FIGURES, None
    if hasattr(os, "fork"):
        share = [draw for number, draw in enumerate(TRAJECTORY_FIGURES, 1) if number in FORKED]
        here = [draw for draw in TRAJECTORY_FIGURES if draw not in share]
        there = _Fork(lambda: draw_trajectory(data, out, share),
                      f"Figs. {', '.join(map(str, FORKED))}")
    try:
        paths = draw_trajectory(data, out, here)
        try:
            cost = pickle.load(messages)
        except EOFError:
            cost = None
        if cost is not None:
            paths += draw_cost(cost, data, out)
    except BaseException:
        if there is not None:
            there.end()
        raise
    if there is not None:
        try:
            paths += there.paths()
        except RuntimeError as err:
            sys.stderr.write(f"{err}\n")
            return 1
    sys.stdout.write(json.dumps(sorted(str(p) for p in paths)))
    return 0


if __name__ == "__main__":
    exit_process(main())
