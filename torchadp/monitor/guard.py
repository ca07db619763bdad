"""What counts as a fault or a loss of excitation during a run, and how each is reported."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from ..utils import validation as check

#: the signals the guard checks, in the order of their bounds
SIGNALS = ("state", "measurement", "control", "C_hat", "W_hat")


@dataclass(frozen=True)
class FaultGuard:
    """What counts as a fault during a run, and what to do about one.

    Every step, the measurement, the plant state and the control must be
    finite with ``|entry| <= state_bound``, and ``C_hat``, ``W_hat`` finite
    with ``|entry| <= weight_bound``.

    Parameters
    ----------
    state_bound, weight_bound : float
        Bounds on the entries (> 0).
    on_fault : {'raise', 'mask'}
        ``'raise'``: write a checkpoint of the last good state (if the loop has
        a checkpoint path), flush the logger and raise :class:`Divergence`.
        ``'mask'``: freeze the faulty run at its last good state, report it
        (a warning, a logger event, ``Trajectory.extra['masked']``) and go on
        with the others; raise only when every run is masked.
    """

    state_bound: float = 1e6
    weight_bound: float = 1e6
    on_fault: str = "raise"

    def __post_init__(self):
        check.positive_float("state_bound", self.state_bound)
        check.positive_float("weight_bound", self.weight_bound)
        if self.on_fault not in ("raise", "mask"):
            raise ValueError(f"on_fault must be 'raise' or 'mask', got {self.on_fault!r}")

    def bounds(self, widths: dict, like: torch.Tensor) -> torch.Tensor:
        """One bound per entry of the signals ``widths`` (``{name: entries}``, in order)."""
        return torch.tensor([self.weight_bound if name in ("C_hat", "W_hat")
                             else self.state_bound for name, width in widths.items()
                             for _ in range(width)], dtype=like.dtype, device=like.device)


@dataclass(frozen=True)
class ExcitationWatch:
    """Report loss of excitation: ``P`` near singular for more than ``window`` s.

    Checked at every recorded sample, for the identifier's ``P1`` and the
    critic's ``P2`` (Remark 3, Lemma 3); each episode gives one
    :class:`ExcitationWarning` and one logger event. With ``relative=True``
    (the default) the measure is ``lambda_min(P)`` divided by the largest
    ``lambda_max(P)`` seen so far in the run: it does not depend on the size
    of the regressor, so one threshold means the same on every plant, and it
    falls both when ``P`` becomes ill-conditioned and when the data stop
    (``P`` then decays at the rate ``ell``). With ``relative=False`` it is
    ``lambda_min(P)`` itself. A report says that the law has stopped correcting the estimate
    along its least excited direction: an estimate that had already converged
    stays where it is (and the report can be ignored), one that had not stays
    wrong until excitation returns (probing, a richer reference).
    """

    threshold: float = 1e-9
    window: float = 1.0
    relative: bool = True

    def __post_init__(self):
        check.positive_float("threshold", self.threshold)
        check.positive_float("window", self.window)
        if not isinstance(self.relative, bool):
            raise ValueError(f"relative must be True or False, got {self.relative!r}")



def find_faults(parts: dict, bounds: torch.Tensor, among: torch.Tensor, step: int,
                t: float) -> dict:
    """``{run: (signal, description)}`` of the runs ``among`` with an entry out of ``bounds``.

    ``parts``: ``{signal: (B, ...)}`` in the order of ``bounds``' entries; a
    run's first bad entry names its signal (NaN counts as bad).
    """
    B = among.shape[0]
    z = torch.cat([s.reshape(B, -1) for s in parts.values()], dim=1)
    bad_entries = ~(z.abs() <= bounds)
    bad = bad_entries.any(dim=1) & among
    if not bool(bad.any()):
        return {}
    edges = torch.tensor([s[0].numel() for s in parts.values()]).cumsum(0).tolist()
    faults = {}
    for b in torch.nonzero(bad).flatten().tolist():
        col = bad_entries[b].nonzero().flatten()[0].item()
        signal = next(name for name, edge in zip(parts, edges) if col < edge)
        value = z[b, col].item()
        kind = "non-finite" if not math.isfinite(value) else "out-of-bound"
        faults[b] = (signal, f"{kind} {signal} ({value:.6g}) at t = {t:.6g} s, step {step}, "
                             f"run {b}")
    return faults


class ExcitationMonitor:
    """An :class:`ExcitationWatch` kept over a run: how long each run's ``P`` has been low.

    :meth:`update` takes the excitation of some samples and returns the
    reports due (one per episode, run and matrix); the caller warns, logs or
    keeps them. Its state (:meth:`state_dict`) goes into checkpoints.
    """

    def __init__(self, watch: ExcitationWatch, batch_size: int, like: torch.Tensor):
        self.watch = watch
        # per run: when its current low episode began (NaN: not low), whether it was reported
        self.low_since = {k: like.new_full((batch_size,), math.nan, dtype=torch.float64)
                          for k in ("P1", "P2")}
        self.reported = {k: like.new_zeros(batch_size, dtype=torch.bool) for k in ("P1", "P2")}
        self.peak = {"P1": like.new_zeros(batch_size), "P2": like.new_zeros(batch_size)}

    def update(self, steps, dt: float, ranges: dict, learning=None) -> list:
        """``[(name, step, runs, text)]``: the loss-of-excitation reports due at ``steps``.

        ``ranges[name]``: ``(lambda_min, lambda_max)`` of ``P1`` or ``P2`` at
        the samples ``steps``, each ``(R, B)``, or None without that law;
        ``learning``: the gate's mask ``(R, B)`` (a gated critic learns nothing).
        A run is reported at the first sample of an episode whose time since the
        episode's first low sample reaches the window; all samples at once, as
        tensors (at 1024 runs a chunk books 100 samples of each).
        """
        reports, watch = [], self.watch
        for name, law_range in ranges.items():
            if law_range is None:
                continue
            lam, top = law_range
            since, reported = self.low_since[name], self.reported[name]
            if watch.relative:
                peak = torch.cummax(torch.cat([self.peak[name][None], top]), 0)[0]
                self.peak[name] = peak[-1]
                peak = peak[1:]
                lam = torch.where(peak > 0, lam / peak.clamp(min=torch.finfo(peak.dtype).tiny),
                                  torch.zeros_like(lam))
            low = lam < watch.threshold
            if name == "P2" and learning is not None:
                low = low & learning
            pending = ~since.isnan()
            if not bool(pending.any()) and not bool(low.any()):
                continue  # the common case: nothing low, nothing pending
            t = torch.tensor([i * dt for i in steps], dtype=since.dtype,
                             device=since.device)[:, None]
            before = torch.cat([pending[None], low[:-1]])  # low at the sample before
            # each episode's first time, carried down its samples (an episode goes on from
            # the last call where it was pending there)
            first = torch.where(low & ~before, t, -math.inf)
            first[0] = torch.where(low[0] & before[0], since, first[0])
            began = torch.cummax(first, 0)[0]
            due = low & (t - began >= watch.window)  # stays so to the episode's end
            newly = due & ~torch.cat([reported[None], due[:-1]])
            self.low_since[name] = torch.where(low[-1], began[-1], math.nan)
            self.reported[name] = due[-1]
            for r in newly.any(1).nonzero().flatten().tolist():
                runs = newly[r].nonzero().flatten().tolist()
                reports.append((name, steps[r], runs, self._text(name, steps[r] * dt, runs)))
        return reports

    def _text(self, name, t, newly) -> str:
        who, what = (("identifier", "C_hat") if name == "P1" else ("critic", "W_hat"))
        watch = self.watch
        measure = (f"lambda_min({name}) / (its largest lambda_max so far)"
                   if watch.relative else f"lambda_min({name})")
        runs = (str(newly) if len(newly) <= 8
                else f"{newly[:8]}".rstrip("]") + f", ...] ({len(newly)} runs)")
        return (f"loss of excitation: {measure} of the {who} below {watch.threshold:g} for "
                f"{watch.window:g} s or more at t = {t:.3f} s, runs {runs}. The law no longer "
                f"corrects {what} along its least excited direction: if {what} had converged "
                f"it stays there and this can be ignored; if not, add excitation (probing, a "
                f"richer reference)")

    def state_dict(self) -> dict:
        """Each run's episode start (None: not low) and reported flag, as lists; the peaks."""
        return {"low_since": {k: [None if math.isnan(v) else v for v in since.tolist()]
                              for k, since in self.low_since.items()},
                "reported": {k: flags.tolist() for k, flags in self.reported.items()},
                "excitation_peak": self.peak}

    def load_state_dict(self, state: dict) -> None:
        like = next(iter(self.peak.values()))
        self.low_since = {k: torch.tensor([math.nan if v is None else v for v in since],
                                          dtype=torch.float64, device=like.device)
                          for k, since in state["low_since"].items()}
        self.reported = {k: torch.tensor(flags, dtype=torch.bool, device=like.device)
                         for k, flags in state["reported"].items()}
        self.peak = dict(state["excitation_peak"])


class ExcitationWarning(UserWarning):
    """An estimator has lost persistent excitation."""


class Divergence(RuntimeError):
    """A run produced a non-finite or out-of-bound signal.

    Attributes: ``step``, ``time``, ``run`` (batch index), ``signal``,
    ``checkpoint`` (the path written, or None) and ``trajectory``: the
    :class:`Trajectory` recorded up to the last good step (no samples when
    the very first one failed).
    """

    def __init__(self, message, step, time, run, signal, checkpoint, trajectory=None):
        super().__init__(message)
        self.step, self.time, self.run, self.signal, self.checkpoint = (
            step, time, run, signal, checkpoint)
        self.trajectory = trajectory
