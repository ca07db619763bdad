"""The main command's process: its figures' process first, then torch.

``python -m experiments.na2014`` and ``torchadp-na2014`` start here, in a
module that does not import torch: the figures' process
(:class:`experiments.na2014_figures.FigureProcess`) starts before torch's
import (1.2 s of the command's warm 3 s on this project's 2-core machine), so
that matplotlib's import there runs beside it and the process is ready when
the loop ends. Started after torch's import, it was still importing then: the
trajectory waited 0.1 s to be taken, and the drawing began later.
"""

from __future__ import annotations

import importlib.util
import sys

from ._cli import exit_process, imports_frozen


def na2014(argv: list[str] | None = None) -> None:
    """Run :func:`experiments.na2014.main` on ``argv`` (the command line's) and exit with its status."""
    argv = sys.argv[1:] if argv is None else argv
    painter = None
    if "--no-figures" not in argv and importlib.util.find_spec("matplotlib") is not None:
        from .na2014_figures import FigureProcess

        painter = FigureProcess()  # main() stops it if the flags want no figures
    with imports_frozen():
        from . import na2014

    exit_process(na2014.main(argv, painter=painter))
