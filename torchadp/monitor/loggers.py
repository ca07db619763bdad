"""A small logger interface; the math never imports tensorboard."""

from __future__ import annotations

import math
import time
from collections import defaultdict
from pathlib import Path

from . import events as _events


class Logger:
    """Where the online loop sends scalars (Lightning-style interface)."""

    def log_metrics(self, metrics: dict[str, float], step: int) -> None:
        """Record scalar ``metrics`` at integer ``step``."""

    def log_hyperparams(self, params: dict, metrics: dict[str, float] | None = None) -> None:
        """Record the run's settings (and, optionally, its final metrics)."""

    def group(self, charts: dict[str, list[str]]) -> None:
        """Ask for the tags in each list to be drawn together under the given title."""

    def log_event(self, tag: str, text: str, step: int) -> None:
        """Record a notable event (a fault, a loss of excitation) as text at ``step``."""

    def beside(self, name: str) -> "Logger":
        """A logger for a second run drawn beside this one (e.g. the true values), or a no-op.

        Its ``flush`` and ``finalize`` come with this logger's.
        """
        return NullLogger()

    def flush(self) -> None:
        """Write out what is buffered."""

    def finalize(self) -> None:
        """Flush and close."""


class NullLogger(Logger):
    """Logs nothing."""


class MemoryLogger(Logger):
    """Keeps everything in memory: ``history[tag] = [(step, value), ...]`` (for tests)."""

    def __init__(self):
        self.history = defaultdict(list)
        self.hyperparams, self.final_metrics, self.charts = {}, {}, {}
        self.events = []  # (step, tag, text)
        self.flushed, self.finalized = 0, False
        self.besides = {}  # name -> MemoryLogger

    def log_metrics(self, metrics, step):
        for tag, value in metrics.items():
            self.history[tag].append((step, float(value)))

    def log_hyperparams(self, params, metrics=None):
        self.hyperparams.update(params)
        self.final_metrics.update(metrics or {})

    def group(self, charts):
        self.charts.update(charts)

    def log_event(self, tag, text, step):
        self.events.append((step, tag, text))

    def beside(self, name):
        return self.besides.setdefault(name, MemoryLogger())

    def flush(self):
        self.flushed += 1

    def finalize(self):
        self.finalized = True


def _wait_for_a_later_second(log_dir) -> None:
    """Wait (under 1 s) until an event file made now sorts after those in ``log_dir``.

    TensorBoard reads a run's event files in the order of their names, which
    start with the second they were made and end with a counter of the
    process: a resumed run's file made in the same second as the interrupted
    one's may sort before it (counter 10 before 9), and then its purge comes
    first and hides nothing.
    """
    seconds = [int(f.name.split(".")[3]) for f in Path(log_dir).glob("events.out.tfevents.*")
               if f.name.split(".")[3].isdigit()]
    if seconds:
        time.sleep(max(0.0, max(seconds) + 1 - time.time()))


def _summary_writer():
    """torch's ``SummaryWriter``, its first import made without tensorboard's remote file systems.

    tensorboard's file layer imports ``boto3`` (S3) and ``fsspec`` where they are installed
    (0.3-0.4 s and 0.09 s here, more than the rest of the writer's import): hidden from that
    one import, tensorboard's file layer in this process has neither (these loggers write
    local paths), and both import as usual after it.
    """
    import sys

    hidden = [name for name in ("boto3", "botocore", "fsspec") if name not in sys.modules]
    sys.modules.update(dict.fromkeys(hidden))  # None there: importing it raises ImportError
    try:
        from torch.utils.tensorboard import SummaryWriter
    finally:
        for name in hidden:
            del sys.modules[name]
    return SummaryWriter


class TensorBoardLogger(Logger):
    """Writes TensorBoard event files under ``log_dir`` (needs the ``tensorboard`` package).

    Grouped tags appear together in the *Custom Scalars* tab (each estimate
    with its true value); hyperparameters in the *HParams* tab, in the same
    event file as the scalars; events in the *Text* tab. :meth:`beside`
    writes a second run in ``log_dir/<name>``, which TensorBoard draws in its
    own colour in the same charts (the online loop puts the true values there,
    under the estimates' tags).

    Parameters
    ----------
    log_dir : path
    purge_step : int, optional
        When resuming a run from a checkpoint taken at step ``s``, pass
        ``s + 1``: events at that step and later, written before the
        interruption, are hidden, so the curves continue without duplicates.
    run : str, optional
        This run's name: its events go to ``log_dir/run`` and those of a run
        :meth:`beside` it to ``log_dir/<name>``, so TensorBoard lists both by
        name (e.g. ``estimates`` and ``truth``). By default they go to
        ``log_dir`` itself, which TensorBoard lists as ``.``.
    flush_secs : float
        How often the event file is brought up to date, in seconds of wall
        time (torch's ``SummaryWriter`` default). What is logged is held in
        memory, each event with its wall time, and written in order at the
        first call ``flush_secs`` or more after the last write, at
        :meth:`flush` and at :meth:`finalize`; the event file is made at the
        first write. Written as they came, through torch's ``SummaryWriter``
        (whose writer checksums each record in pure Python on a thread of its
        own, holding the GIL beside the loop), the paper's run's scalars made
        its 0.25 s loop 0.36 s on this project's 2-core machine. ``0`` writes
        each call at once. The events are written by :mod:`torchadp.monitor.events`
        (tensorboard's protocol buffers, not its writer).
    """

    def __init__(self, log_dir: str, purge_step: int | None = None, run: str | None = None,
                 flush_secs: float = 120.0):
        if run is not None and (not isinstance(run, str) or not run or "/" in run):
            raise ValueError(f"run must be a non-empty name without '/', got {run!r}")
        if not (isinstance(flush_secs, (int, float)) and not isinstance(flush_secs, bool)
                and math.isfinite(flush_secs) and flush_secs >= 0):
            raise ValueError(f"flush_secs must be a finite number >= 0, got {flush_secs!r}")
        self._dir = Path(log_dir) if run is None else Path(log_dir) / run
        self._dir.mkdir(parents=True, exist_ok=True)  # a place it cannot write fails here
        self.log_dir, self.purge_step, self.besides = log_dir, purge_step, {}
        self.flush_secs, self._held, self._written = flush_secs, [], time.monotonic()
        self._file = self._writer = None
        self._finalized = False

    @property
    def writer(self):
        """torch's ``SummaryWriter`` in this run's directory, for what this logger does not write.

        Images, histograms, graphs: made (and tensorboard's writer imported)
        at first use, it writes a file of its own beside this logger's
        (``*.writer``), flushed and closed with it.
        """
        if self._writer is None:
            SummaryWriter = _summary_writer()
            if self.purge_step is not None:
                # this logger's file purges the interrupted run's later events; the writer's
                # is made after it and sorts after it, so that purge does not hide its events
                self._open()
                _wait_for_a_later_second(self._dir)
            self._writer = SummaryWriter(log_dir=str(self._dir), filename_suffix=".writer")
        return self._writer

    def _open(self) -> None:
        """Make the event file, if not made yet."""
        if self._file is None:
            if self.purge_step is not None:
                _wait_for_a_later_second(self._dir)
            self._file = _events.EventFile(self._dir, self.purge_step)

    def _hold(self, summary, *args, step: int = 0) -> None:
        """``summary(*args)`` at ``step`` now or at the next write (see ``flush_secs``)."""
        self._held.append((summary, args, step, time.time()))
        if time.monotonic() - self._written >= self.flush_secs:
            self._write_held()

    def _write_held(self) -> None:
        """What is held, written in order to the event file (made at the first write)."""
        self._open()
        held, self._held = self._held, []
        events = []
        for summary, args, step, walltime in held:
            made = summary(*args)
            events += [_events.event(one, step, walltime)
                       for one in (made if isinstance(made, list) else [made])]
        self._file.write(events)
        self._written = time.monotonic()

    def log_metrics(self, metrics, step):
        if metrics:
            self._hold(_events.scalars, dict(metrics), step=step)

    def log_hyperparams(self, params, metrics=None):
        clean = {k: (v if isinstance(v, (int, float, str, bool)) else str(v))
                 for k, v in params.items()}
        metrics = dict(metrics or {})
        self._hold(_events.hparams, clean, metrics)
        if metrics:  # the metrics' values, at step 0, where the HParams tab finds them
            self._hold(_events.scalars, metrics)

    def group(self, charts):
        import re

        # a chart's tags are regular expressions to TensorBoard: anchored, so that a tag
        # does not also draw the tags it is a prefix of
        self._hold(_events.custom_scalars, {"torchadp": {
            title: [f"^{re.escape(t)}$" for t in tags] for title, tags in charts.items()}})

    def log_event(self, tag, text, step):
        self._hold(_events.text, tag, text, step=step)

    def beside(self, name):
        if name not in self.besides:
            self.besides[name] = TensorBoardLogger(Path(self.log_dir) / name, self.purge_step,
                                                   flush_secs=self.flush_secs)
        return self.besides[name]

    def flush(self):
        self._write_held()
        if self._writer is not None:
            self._writer.flush()
        for logger in self.besides.values():
            logger.flush()

    def finalize(self):
        if self._held or not self._finalized:  # a file even if nothing was logged
            self._write_held()
            self._file.close()
            self._file, self._finalized = None, True
        if self._writer is not None:
            self._writer.close()
        for logger in self.besides.values():
            logger.finalize()
