"""What the experiments' command lines share: one-line errors, and no files left by a refused run."""

from __future__ import annotations

import argparse
import atexit
import contextlib
import gc
import os
import shutil
import sys


class Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit status 2, no usage dump
        sys.stderr.write(f"{self.prog}: error: {message}\n")
        sys.exit(2)


#: the --compile choices, as OnlineLoop's compile takes them
COMPILE = {"auto": "auto", "on": True, "off": False}


def exit_process(code: int):
    """End a command's process with exit status ``code``, skipping the interpreter's teardown.

    For a command's ``__main__`` only, once its files are written and closed.
    After torch's import, Python's teardown (every module's objects freed one
    by one, and the garbage collector's passes over them) took 0.3 to 0.4 s of
    the main command's 3 s warm process on this project's 2-core machine,
    matplotlib's 0.15 s of its figures' process. The exit handlers still run
    (``atexit``: loggers, temporary files, pools) and the standard streams are
    flushed; what is skipped is freeing memory the system takes back anyway
    (and a thread still running is ended: the commands leave none).
    """
    _flush()
    atexit._run_exitfuncs()
    _flush()
    os._exit(code)


@contextlib.contextmanager
def imports_frozen():
    """A command's imports with the cyclic garbage collector off, their objects frozen after.

    For a command's ``__main__`` only. ``import torch`` and the experiment's imports make
    about a million objects that live as long as the process; the collector's full passes
    over them (three in the main command's warm process, 13, 42 and 72 ms on this
    project's 2-core machine, the last during the summary) find nothing to free.
    Collected nowhere during the imports, then moved to the collector's permanent
    generation (``gc.freeze``), they are passed over by no later collection; the
    collector runs as usual on what is made after.
    """
    enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        gc.freeze()
        if enabled:
            gc.enable()


def _flush():
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(OSError, ValueError):  # a closed pipe or stream
            stream.flush()


def number_or_none(text: str):
    """A number, or ``None`` for 'none' (no bound, no gate)."""
    return None if text.lower() == "none" else float(text)


def remove_new(out, before) -> None:
    """Remove what this run created under ``out`` (all of it if ``out`` was new)."""
    if out is None or not out.exists():
        return
    if before is None:
        shutil.rmtree(out)
        return
    for path in sorted(set(out.rglob("*")) - before, reverse=True):
        if path.is_dir():
            shutil.rmtree(path, ignore_errors=True)
        else:
            path.unlink(missing_ok=True)


def optional_figure(make, *args) -> str:
    """``', PATH'`` of the figure ``make(*args)`` writes, or ``''`` (and a note) without matplotlib."""
    try:
        return f", {make(*args)}"
    except ImportError:
        print("matplotlib is not installed: figure skipped (pip install '.[plots]')")
        return ""


def save_figure(fig, path, dpi: int = 110):
    """Lay out ``fig``, write it to ``path``, close it; returns ``path``."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path
