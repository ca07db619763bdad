"""A small logger interface; the math never imports tensorboard."""

from __future__ import annotations

from collections import defaultdict


class Logger:
    """Where the online loop sends scalars (Lightning-style interface)."""

    def log_metrics(self, metrics: dict[str, float], step: int) -> None:
        """Record scalar ``metrics`` at integer ``step``."""

    def log_hyperparams(self, params: dict, metrics: dict[str, float] | None = None) -> None:
        """Record the run's settings (and, optionally, its final metrics)."""

    def group(self, charts: dict[str, list[str]]) -> None:
        """Ask for the tags in each list to be drawn together under the given title."""

    def finalize(self) -> None:
        """Flush and close."""


class NullLogger(Logger):
    """Logs nothing."""


class MemoryLogger(Logger):
    """Keeps everything in memory: ``history[tag] = [(step, value), ...]`` (for tests)."""

    def __init__(self):
        self.history = defaultdict(list)
        self.hyperparams, self.final_metrics, self.charts = {}, {}, {}
        self.finalized = False

    def log_metrics(self, metrics, step):
        for tag, value in metrics.items():
            self.history[tag].append((step, float(value)))

    def log_hyperparams(self, params, metrics=None):
        self.hyperparams.update(params)
        self.final_metrics.update(metrics or {})

    def group(self, charts):
        self.charts.update(charts)

    def finalize(self):
        self.finalized = True


class TensorBoardLogger(Logger):
    """Writes TensorBoard event files under ``log_dir`` (needs the ``tensorboard`` package).

    Grouped tags appear together in the *Custom Scalars* tab (each estimate
    with its true value); hyperparameters in the *HParams* tab, in the same
    event file as the scalars.
    """

    def __init__(self, log_dir: str):
        from torch.utils.tensorboard import SummaryWriter

        self.writer = SummaryWriter(log_dir=str(log_dir))

    def log_metrics(self, metrics, step):
        for tag, value in metrics.items():
            self.writer.add_scalar(tag, float(value), global_step=step)

    def log_hyperparams(self, params, metrics=None):
        from torch.utils.tensorboard.summary import hparams

        clean = {k: (v if isinstance(v, (int, float, str, bool)) else str(v))
                 for k, v in params.items()}
        metrics = dict(metrics or {})
        for summary in hparams(clean, metrics):
            self.writer.file_writer.add_summary(summary)
        for tag, value in metrics.items():
            self.writer.add_scalar(tag, float(value))

    def group(self, charts):
        layout = {"torchadp": {title: ["Multiline", tags] for title, tags in charts.items()}}
        self.writer.add_custom_scalars(layout)

    def finalize(self):
        self.writer.flush()
        self.writer.close()
