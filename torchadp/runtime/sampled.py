"""The controller of a real plant: a measurement every ``dt`` in, the control to hold out."""

from __future__ import annotations

import collections
import math
from typing import Callable, NamedTuple

import numpy as np
import torch

from .. import compile as compiling
from ..monitor.guard import ExcitationMonitor, ExcitationWatch, FaultGuard
from ..monitor.loggers import Logger, NullLogger
from ..optim.base import eigenvalue_range
from ..utils import validation as check
from .controller_state import ControllerState
from .improving import SearchWorker, snapshot
from .loop_options import check_improvement
from .reference import ReferenceBlocks, check_signal
from .sample_graph import compiled_run, sample_function
from .step import OnlineStep, Packing, out_of_bounds, solves_written_out


#: samples between a call's checks on the policy improvement's worker, where no
#: housekeeping does them
CHECK_EVERY = 10


class Report(NamedTuple):
    """Something the controller met and answered: a late sample, a bad measurement, a fault."""

    step: int  #: the grid sample it concerns
    t: float  #: the time the caller gave
    #: 'stale', 'dropout', 'late', 'gap', 'measurement', 'fault', 'excitation', 'improvement'
    #: or 'input_gain'
    kind: str
    runs: tuple  #: the runs concerned
    text: str


class SampledController(ControllerState):
    """The tracking controller of a real plant: ``u = controller(t, y)`` every ``dt``, learning inside.

    At each sample ``t_i = i dt`` the caller passes the measurement ``y`` of
    the plant's state and holds the control returned until the next sample.
    Inside, the sample goes through :meth:`OnlineStep.sample
    <torchadp.OnlineStep.sample>`, the code the simulated loop runs: fed a
    simulated run's measurements, the controller gives that run's controls
    and estimates bit for bit. With ``compile=True`` a sample is one graph
    of bounded cost (on CPU packaged ahead of time, :mod:`torchadp.aot`);
    the state then stays packed between samples, and :meth:`sync` (called by
    :meth:`state_dict`, :attr:`C_hat`, :attr:`W_hat` and the excitation
    watch) writes it back into the modules and laws.

    **Timing.** ``t`` is taken at its nearest grid sample ``i``:

    * ``i`` the next sample: the sample is taken.
    * ``i`` later (a late sample, or samples missed, ``1 < i - last <=
      max_gap``): the sample is taken over the interval it closes,
      ``(i - last) dt``, during which the control was held; the filters (4)
      are exact for a held input and the laws integrate over that interval.
      Reported ``'late'`` (unless dropouts that the caller reported explain
      the gap). Eager for that sample.
    * ``i - last > max_gap``: the filters restart at this measurement, as at
      the first sample; the estimates and the laws' ``P``, ``Q`` go on.
      Reported ``'gap'``.
    * ``i`` not later than the last sample taken (a repeated or early
      sample): nothing is taken, the held control is returned, ``'stale'``.
    * ``y`` None (a dropout): nothing is taken, the safe control (below) is
      returned, ``'dropout'``; the next sample then closes the longer interval.

    **Faults.** A run whose measurement is non-finite or beyond
    ``guard.state_bound`` takes nothing (``'measurement'``), and one whose
    sample would give a non-finite or out-of-bound control or estimate keeps
    its state from before it (``'fault'``); both get the *safe control*: the
    control held until then, or ``fallback(t, y_last)`` where given
    (``y_last``: the last measurement taken, ``(B, n)``; before any, zeros).
    Nothing the plant does makes a call raise (a measurement of the wrong
    shape is the caller's error: ``ValueError``): every report is a
    :class:`Report` in :attr:`reports` (the latest 1000), counted in
    :attr:`counts`, sent to the logger as an event and to ``on_report``. In a
    batch the runs share the clock: a run that took nothing at a sample the
    others took goes on with the next one.

    Parameters
    ----------
    controller, identifier_law, critic_law, dt, critic_gate
        As for :class:`~torchadp.OnlineLoop`.
    reference : callable
        ``t (K,) -> (xd, xd_dot)``, vectorised as for the loop; evaluated
        ahead on blocks of ``lookahead`` grid samples (one block a
        ``lookahead``-th of the samples costs more: the latency's maximum).
    probing : callable, optional
        ``t -> (B, m)`` added to the control, at the middle of the interval.
    guard : FaultGuard or None, default FaultGuard()
        Bounds on the measurement (``state_bound``), the control and the
        estimates; None: no checks.
    fallback : callable, optional
        ``(t, y_last) -> (B, m)``: the safe control.
    max_gap : int, default 10
        The longest interval (in samples) a late sample closes.
    compile : bool, default False
        The sample as one graph. For ``p``, ``l``, ``m`` up to
        :data:`~torchadp.runtime.step.COMPILE_MAX_FEATURES` its solves are
        written out; above, the graph calls torch.linalg's (and, where the law
        takes it, the Krylov step), its package built in SIMD C++. At
        ``p = 128`` a call took a median of 292 us compiled, 1.8 ms eagerly
        (the law's ``p x p`` step is most of it; docs/real-plant.md).
    excitation_watch : ExcitationWatch or None, default ExcitationWatch()
        Checked every ``watch_every`` samples (eigenvalues: kept off most samples); by
        :meth:`housekeeping` in two halves, the eigenvalues and, a sample later, the
        verdict.
    logger : Logger, optional
    on_report : callable, optional
        Called with each :class:`Report`, inside the call that met it.
    policy_improvement : PolicyImprovement, optional
        Improves the critic's policy every ``policy_improvement.every``
        seconds of the sample clock, off the deadline: see below.
    improve_in : 'process' or 'thread', default 'process'
        Where each search runs (:class:`~torchadp.runtime.improving.SearchWorker`):
        a process disturbs the samples less; a thread takes objects that do not pickle.
    improve_cores : set of int, optional
        The cores the search runs on; default the last core this process may
        use. Keep the thread that calls the controller off them.
    improve_timeout : float, optional
        Seconds of the sample clock after its snapshot within which a search's
        weights are taken; a later result is dropped (its model is old).
        Default: ten improvement periods.

    **Policy improvement.** The search (:meth:`PolicyImprovement.improve
    <torchadp.improvement.PolicyImprovement.improve>`, its truth-free gate
    included) runs in a worker, on a snapshot of the identified model
    (``C_hat``, the identifier law's state), of ``W_hat`` and of the error
    scale: the largest ``|y - xd|`` the controller has seen. The controller
    takes the snapshot when an improvement is due and, once the worker is
    done, swaps the weights it took (only a finite, lower ``J_hat``, as in the
    loop) into the state between two samples, for all runs at once; one search
    is under way at a time. Both happen in :meth:`housekeeping` (where it is
    never called, inside the call at every tenth sample, which then costs that
    much more). A search that raises or ends late is reported
    ``'improvement'`` and its weights dropped; either way no sample waits for
    it. :meth:`state_dict` holds the improvement's state as of its last
    search taken: a checkpoint taken while a search is under way drops that
    search, and a controller restored from it searches again at its next due
    sample. Call :meth:`close` to stop the worker.
    """

    def __init__(self, controller, identifier_law, critic_law, dt: float, reference: Callable,
                 *, probing: Callable | None = None, critic_gate: float | None = None,
                 guard: FaultGuard | None = FaultGuard(), fallback: Callable | None = None,
                 max_gap: int = 10, compile: bool = False,
                 excitation_watch: ExcitationWatch | None = ExcitationWatch(),
                 watch_every: int = 1000, lookahead: int = 1000, logger: Logger | None = None,
                 on_report: Callable | None = None, carry_over: bool = False,
                 policy_improvement=None, improve_in: str = "process",
                 improve_cores=None, improve_timeout: float | None = None):
        self._gated = critic_law is not None and critic_gate is not None
        self._synced = True
        super().__init__(controller, identifier_law, critic_law, dt, critic_gate)
        for name, value in (("max_gap", max_gap), ("watch_every", watch_every),
                            ("lookahead", lookahead)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        for name, value, want in (("guard", guard, FaultGuard),
                                  ("excitation_watch", excitation_watch, ExcitationWatch)):
            if value is not None and not isinstance(value, want):
                raise ValueError(f"{name} must be a {want.__name__} or None, got {value!r}")
        if compile not in (True, False):
            raise ValueError(f"compile must be True or False, got {compile!r}")
        if compile:
            compiling.check_supported("compile=True")
        for name, value in (("fallback", fallback), ("on_report", on_report)):
            if value is not None and not callable(value):
                raise ValueError(f"{name} must be callable or None, got {value!r}")
        ident = controller.identifier
        self.B, self.n, self.m = ident.batch_size, ident.n, ident.m
        sizes = dict(p=ident.p, l=controller.critic.l, m=ident.m)
        # small laws write their solves out; larger ones call torch.linalg's inside the graph
        self._written_out = solves_written_out(**sizes)
        self.dtype, self.device = ident.A.dtype, ident.A.device
        if probing is not None:
            check_signal("probing", probing, self.B, self.m, self.dtype, self.device)
        check_improvement(policy_improvement, identifier_law)
        if not carry_over:
            self.warn_on_carry_over(policy_improvement)
        self.fallback = fallback
        self.max_gap, self.watch_every, self.lookahead = max_gap, watch_every, lookahead
        self._blocks = ReferenceBlocks(reference, probing, ident.regressor, dt, self.B, self.n,
                                       self.dtype, self.device, lookahead)
        self.compile, self.logger, self.on_report = compile, logger or NullLogger(), on_report
        self.watch = excitation_watch
        self.monitor = ExcitationMonitor(excitation_watch, self.B, ident.A)
        like = ident.A
        self._bounds = None if guard is None else (
            guard.bounds({"measurement": self.n}, like),
            guard.bounds({"control": self.m, "C_hat": ident.p * self.n,
                          "W_hat": controller.critic.l}, like))
        self.index = None  # the grid sample last taken
        self._next = None  # the sample the common path expects
        self.counts = collections.Counter()
        self.reports = collections.deque(maxlen=1000)
        self._dropped = 0  # samples not taken since the last one taken
        self.packaged = None  # the compiled sample's package, where it runs from one
        self._packing = self._buffer = self._run = self._inputs_numpy = None
        self._checked, self._housekeeper, self._watched = guard is not None, False, 0
        self._verdict = None  # a staged excitation watch's eigenvalues, its verdict to come
        self.improvement, self._worker, self._search = policy_improvement, None, None
        self.search_s = []  # each search's wall time in the worker, s
        self._improve_at = math.inf  # the next sample at which the call does the improvement's work
        if policy_improvement is not None:
            self._improve_steps = max(1, round(policy_improvement.every / dt))
            timeout = (10 * policy_improvement.every if improve_timeout is None
                       else check.positive_float("improve_timeout", improve_timeout))
            self._timeout_steps = round(timeout / dt)
            self._worker = SearchWorker(controller, identifier_law, reference,
                                        policy_improvement, improve_in, improve_cores)
            self.error_scale = like.new_zeros(self.B)  # the largest |y - xd| seen, per run
            self._error_scale_numpy = (self.error_scale.numpy()
                                       if self.device.type == "cpu" else None)
            self._due = self._improve_at = self._improve_steps

    # -- the real-time call ----------------------------------------------------
    def __call__(self, t: float, y) -> torch.Tensor:
        """The control ``(B, m)`` to hold from ``t`` to the next sample, given the measurement ``y``."""
        i = round(t / self.dt)
        inputs = self._inputs_numpy
        if i != self._next or inputs is None or y is None or isinstance(y, torch.Tensor):
            return self._special(i, t, y)
        # the common path, kept to a few Python operations: a sample costs microseconds
        blocks = self._blocks
        j = i - blocks.start
        if j >= self.lookahead:
            j = blocks.load(i)
        try:
            inputs[:, :self.n] = y
        except ValueError:  # (a shape numpy cannot broadcast: the caller's error)
            self._measurement(y)
            raise
        inputs[:, self.n] = j
        self._run()
        return self._answer(i, t)

    def _answer(self, i, t):
        """The control of the sample just run (into the buffer): checked, booked, returned."""
        if self._checked and self._any_flag():
            return self._faulty(i, t)
        self.index, self._next, self._dropped, self._synced = i, i + 1, 0, False
        if not self._housekeeper:
            if i - self._watched >= self.watch_every and self.watch is not None:
                self._watch_excitation(i)
            if i >= self._improve_at:
                self._improve_at = i + CHECK_EVERY
                self._improvement_work(i)
        return self._control()

    def _special(self, i, t, y):
        """A call off the common path: the first sample, a dropout, a late or stale sample."""
        if y is None:
            self._dropped += 1
            self._report(i, t, "dropout", "no measurement (dropout): the safe control")
            return self._safe(t)
        if self.index is None or i - self.index > self.max_gap:
            return self._start(i, t, self._measurement(y))
        gap = i - self.index
        if gap <= 0:
            self._report(i, t, "stale", f"a sample at t = {t:.6g} s (grid sample {i}) not "
                         f"after the last one taken ({self.index}): the held control")
            return self._held()
        self._set_inputs(y, self._blocks.row(i))
        if gap == 1:  # the next sample, from a tensor (or off the CPU)
            self._run()
            return self._answer(i, t)
        if gap > self._dropped + 1:
            self._report(i, t, "late", f"a sample {gap} sample intervals after the last one "
                         f"taken: taken over that interval")
        function = self._function(self.step_over(gap))
        with torch.no_grad():
            self._buffer.copy_(function(self._state, self._inputs, self._blocks.table))
        return self._answer(i, t)

    def _start(self, i, t, y):
        """The first sample, or a restart after a gap: the filters start at ``y``."""
        if self._bounds is not None and bool(out_of_bounds((y,), self._bounds[0]).any()):
            self._dropped += 1
            self._report(i, t, "measurement", "a measurement non-finite or out of bounds "
                         "before the filters (re)start: the safe control")
            return self._safe(t)
        if self.index is not None:
            self._report(i, t, "gap", f"{i - self.index} samples since the last one taken "
                         f"(more than max_gap = {self.max_gap}): the filters restart")
        self.sync()
        kept = {k: v.clone() for k, v in ControllerState.live(self).items()
                if isinstance(v, torch.Tensor)} if self.index is not None else None
        self.start(y, *self._blocks.parts(i))
        if kept is not None and self._bounds is not None and bool(out_of_bounds(
                (self.u, self.inplace["C_hat"], self.inplace["W_hat"]), self._bounds[1]).any()):
            self.put(kept)
            self._report(i, t, "fault", "the restart would give a non-finite or out-of-bound "
                         "control or estimate: the state kept, the safe control")
            return self._safe(t)
        self._pack()
        self.index, self._next, self._dropped = i, i + 1, 0
        return self._control()

    def _faulty(self, i, t):
        """Runs with a bad measurement or step kept their state (in the graph): the safe control."""
        flags = self._buffer[self._width + self.m:]
        bad_y, bad_step = flags[0] > 0, flags[1] > 0
        for kind, bad, text in (("measurement", bad_y, "a non-finite or out-of-bound "
                                 "measurement: nothing taken, the safe control"),
                                ("fault", bad_step & ~bad_y, "the sample would give a "
                                 "non-finite or out-of-bound control or estimate: the state "
                                 "kept, the safe control")):
            if bool(bad.any()):
                self._report(i, t, kind, text, runs=torch.nonzero(bad).flatten().tolist())
        good = ~(bad_y | bad_step)
        if bool(good.any()):  # the others go on
            self.index, self._next, self._dropped, self._synced = i, i + 1, 0, False
        else:  # like a dropout: the next sample closes the longer interval
            self._dropped += 1
            self._next = None
        return torch.where(good[:, None], self._control(), self._safe(t))

    def _safe(self, t):
        """The fallback policy's control at the last measurement taken, else the held control."""
        if self.fallback is None:
            return self._held()
        last = (torch.zeros(self.B, self.n, dtype=self.dtype, device=self.device)
                if self.index is None else self._packing.unpack(self._state)["identifier.x"])
        return self.fallback(t, last)

    def _held(self):
        if self.index is None:
            return torch.zeros(self.B, self.m, dtype=self.dtype, device=self.device)
        return self._control()

    def _control(self):
        """The control in the buffer, as the caller's own ``(B, m)`` tensor."""
        if self._numpy is not None:
            return torch.from_numpy(self._control_numpy.copy())
        return self._buffer[self._width:self._width + self.m].T.clone()

    def _any_flag(self) -> bool:
        if self._numpy is not None and self.B == 1:
            return bool(self._numpy[self._flag_row, 0] or self._numpy[self._flag_row + 1, 0])
        return bool(self._buffer[self._flag_row:self._flag_row + 2].any())

    # -- reports ---------------------------------------------------------------
    def _report(self, i, t, kind, text, runs=None):
        runs = tuple(range(self.B)) if runs is None else tuple(runs)
        report = Report(i, float(t), kind, runs, f"t = {float(t):.6g} s: {text}")
        self.counts[kind] += 1
        self.reports.append(report)
        self.logger.log_event(f"events/controller_{kind}", report.text, step=max(i, 0))
        if self.on_report is not None:
            self.on_report(report)

    def _watch_excitation(self, i, staged=False):
        """The excitation watch at sample ``i``, read from the packed state (no sync).

        ``staged`` (between samples): the eigenvalues now, the watch's verdict at the
        next call (:meth:`_watch_verdict`): at 64 features the whole took 1.6 ms in a
        real-time loop, more than a sample's slack at 1 kHz.
        """
        self._watched = i
        state = self._packing.unpack(self._state, {"C_hat"} | {
            f"{name}.{k}" for name in ("identifier_law", "critic_law")
            if (law := getattr(self, name)) is not None for k in law.STATE})
        matrices = self.step_over(1).excitation_matrices(state)
        ranges = {key: tuple(v[None] for v in eigenvalue_range(matrices[key]))
                  if key in matrices else None for key in ("P1", "P2")}
        learning = None if self.learning is None else self.learning[None]
        self._verdict = (i, ranges, learning, state["C_hat"].clone())
        if not staged:
            self._watch_verdict()

    def _watch_verdict(self):
        """The reports of the excitation watch :meth:`_watch_excitation` left (if any)."""
        if self._verdict is None:
            return
        (i, ranges, learning, C_hat), self._verdict = self._verdict, None
        for name, step, runs, text in self.monitor.update([i], self.dt, ranges, learning):
            self._report(step, step * self.dt, "excitation", text, runs=runs)
        runs = self.input_bound_news(C_hat)
        if runs:
            self._report(i, i * self.dt, "input_gain", "the learnt input matrix B_hat has "
                         "reached the boundary of its input_set: the identifier law holds it "
                         "there", runs=runs)

    # -- the state ---------------------------------------------------------------
    def live(self) -> dict:
        self.sync()
        return super().live()

    @property
    def learning(self):
        """The gate's mask at the last sample taken, ``(B,)`` (gated critic), else None."""
        if self._gated and not self._synced:  # read from the buffer only when asked
            return self._buffer[-1] > 0
        return self._learning

    @learning.setter
    def learning(self, mask):
        self._learning = mask

    def sync(self) -> None:
        """Write the packed state into the modules and laws (kept packed between samples)."""
        if not self._synced:
            if self._gated:
                self._learning = self._buffer[-1] > 0
            self.put({k: v.clone() for k, v in self._packing.unpack(self._state).items()})
            self._synced = True

    @property
    def C_hat(self) -> torch.Tensor:
        """The identifier's estimate now, ``(B, p, n)``."""
        self.sync()
        return self.inplace["C_hat"]

    @property
    def W_hat(self) -> torch.Tensor:
        """The critic's weights now, ``(B, l)``."""
        self.sync()
        return self.inplace["W_hat"]

    def state_dict(self) -> dict:
        """The modules', laws' and held control's state, the sample clock and the reports' counts."""
        self.sync()
        state = {**super().state_dict(), "index": self.index, "counts": dict(self.counts),
                 "dropped": self._dropped, **self.monitor.state_dict()}
        if self.improvement is not None:  # as of its last search taken (see the class docstring)
            state.update(improvement=self.improvement.state_dict(),
                         error_scale=self.error_scale.clone(), improvement_due=self._due)
        return state

    def load_state_dict(self, state: dict) -> None:
        super().load_state_dict(state)
        self.index, self._dropped = state["index"], state["dropped"]
        self.counts = collections.Counter(state["counts"])
        self.monitor.load_state_dict(state)
        if self.improvement is not None and state.get("improvement") is not None:
            self.improvement.load_state_dict(state["improvement"])
            self.error_scale.copy_(state["error_scale"])
            self._due = state["improvement_due"]
            self._search = None  # a search under way belongs to the state left: dropped
            self._improve_at = 0 if self.index is None else self.index
        self._next = None if self.index is None else self.index + 1
        if self.index is not None:
            self._blocks.row(self.index + 1)
            self._pack()

    # -- the buffers: state, inputs, reference ---------------------------------
    def _pack(self):
        """The modules' and laws' state packed into the buffer, and the sample's graph for it.

        The buffer ``(width + m + flags, B)`` holds the state, then the control
        and the flags of the last sample; a sample's graph writes all of it.
        """
        live = ControllerState.live(self)
        packing = Packing(live, 1)
        layout_changed = self._packing is None or packing.slices != self._packing.slices
        self._packing, self._width = packing, packing.width
        flags = (2 if self._bounds is not None else 0) + (1 if self._gated else 0)
        if layout_changed:
            B, like = self.B, dict(dtype=self.dtype, device=self.device)
            self._buffer = torch.zeros(self._width + self.m + flags, B, **like)
            self._state = self._buffer[:self._width]
            self._inputs = torch.zeros(B, self.n + 1, **like)  # the measurement and the row
            self._numpy = self._buffer.numpy() if self.device.type == "cpu" else None
            self._inputs_numpy = self._inputs.numpy() if self.device.type == "cpu" else None
            self._flag_row = self._width + self.m
            self._control_numpy = (None if self._numpy is None
                                   else self._numpy[self._width:self._flag_row].T)
        self._state.copy_(packing.pack(live, self.dtype))
        self._buffer[self._width:self._width + self.m] = self.u.T
        self._buffer[self._width + self.m:] = 0
        if self._gated and self._learning is not None:
            self._buffer[-1] = self._learning.to(self.dtype)
        self._synced = True
        if layout_changed:
            self._build()

    def _measurement(self, y) -> torch.Tensor:
        """``y`` as a ``(B, n)`` tensor of the controller's dtype and device."""
        y = torch.as_tensor(y, dtype=self.dtype, device=self.device)
        if y.numel() != self.B * self.n or y.ndim > 2:
            raise ValueError(f"y must be a measurement of shape ({self.B}, {self.n})"
                             f"{f' or ({self.n},)' if self.B == 1 else ''}, got "
                             f"{tuple(y.shape)}")
        return y.reshape(self.B, self.n)

    def _set_inputs(self, y, j):
        """The measurement and the reference's row ``j`` into the graph's input."""
        inputs = self._inputs_numpy
        if inputs is not None and not isinstance(y, torch.Tensor):
            inputs[:, :self.n] = y  # numpy: no torch call on the common path
            inputs[:, self.n] = j
        else:
            self._inputs[:, :self.n] = self._measurement(y)
            self._inputs[:, self.n] = j

    def housekeeping(self) -> None:
        """Work that need not delay a control: call it after sending each control, when idle.

        It evaluates the reference's next block before it is needed and runs
        the excitation watch when due (its eigenvalues, then at the next call its
        verdict, each well within a sample at 1 kHz). Once it has been called, the
        controller leaves the watch to it; the next block it leaves to it
        while it is ready in time (otherwise a call evaluates it: a latency of
        about a millisecond at the paper's example).
        """
        self._housekeeper = True
        if self.index is None:
            return
        if self._verdict is not None:
            self._watch_verdict()
        elif self.index - self._watched >= self.watch_every and self.watch is not None:
            self._watch_excitation(self.index, staged=True)
        self._blocks.prepare(self.index)
        if self.improvement is not None:
            self._improvement_work(self.index)

    # -- the policy improvement, between samples -------------------------------
    def _improvement_work(self, i):
        """The error scale updated; a finished search's weights taken, or a due one started."""
        if self.index is None:
            return
        xd = self._blocks.xd(self.index)
        if self._inputs_numpy is not None:  # numpy on the CPU: a few microseconds a sample
            e = self._inputs_numpy[:, :self.n] - xd
            np.maximum(self._error_scale_numpy, np.sqrt((e * e).sum(-1)),
                       out=self._error_scale_numpy)
        else:
            e = self._inputs[:, :self.n] - xd
            self.error_scale.copy_(torch.maximum(self.error_scale, e.norm(dim=-1)))
        if self._search is not None:
            if self._search[1].done():
                self._finish(i)
        elif i >= self._due:
            self._due = i + self._improve_steps
            # the packed state as the samples left it: no sync (one copy, not one per tensor)
            self._search = (i, self._worker.submit(snapshot(
                self._state, self._packing, self.improvement, i * self.dt, self.error_scale)))

    def _finish(self, i):
        """Take a finished search's weights (at most ``improve_timeout`` old), else report it."""
        (started, future), self._search = self._search, None
        t = i * self.dt
        error = future.exception()
        if error is not None:
            self._report(i, t, "improvement", f"the policy improvement's search from "
                         f"t = {started * self.dt:.6g} s raised {type(error).__name__}: "
                         f"{error}; no weights taken")
            return
        if i - started > self._timeout_steps:
            self._report(i, t, "improvement", f"the policy improvement's search from "
                         f"t = {started * self.dt:.6g} s ended {(i - started) * self.dt:.3g} s "
                         f"after its snapshot (more than improve_timeout): dropped")
            return
        result = future.result()
        record = result["record"]
        self.search_s.append(result["search_s"])
        history = self.improvement.history
        if record is not None:  # the call's record, with when its weights came
            history = [*history, {**record, "t_taken": t, "search_s": result["search_s"]}]
        self.improvement.load_state_dict({**result["improvement"], "history": history})
        taken = result["taken"].to(self.device)
        if record is None or not bool(taken.any()):
            return
        # into the packed state, between two samples: the next one runs on the new weights
        start, width = self._packing.slices["W_hat"][:2]
        W_now = self._state[start:start + width]
        W_now.copy_(torch.where(taken[None, :], result["W_hat"].to(W_now).T, W_now))
        self._synced = False
        self.logger.log_metrics({f"{'' if self.B == 1 else f'run{b}/'}critic/J_hat":
                                 record["J_new"][b] for b in range(self.B) if record["taken"][b]},
                                step=i)
        self._report(i, t, "improvement", f"the policy improvement's search from "
                     f"t = {started * self.dt:.6g} s gave new weights",
                     runs=taken.nonzero().flatten().tolist())

    def wait_for_search(self, timeout: float | None = None) -> bool:
        """Wait for the search under way (up to ``timeout`` s) and take its result now.

        For a plant simulated faster than real time (a run then does not depend
        on the machine's speed); a real-time loop never waits. False where
        none was under way or it did not end in time.
        """
        if self._search is None:
            return False
        try:
            self._search[1].exception(timeout)
        except TimeoutError:
            return False
        self._finish(self.index)
        return True

    @property
    def searching(self) -> bool:
        """Whether a policy improvement's search is under way."""
        return self._search is not None

    def close(self) -> None:
        """Stop the policy improvement's worker (a search under way is dropped)."""
        if self._worker is not None:
            self._worker.close()
            self._search = None

    # -- the sample as one graph ---------------------------------------------
    def _function(self, step):
        return sample_function(step, self._packing, self._blocks.rows, self._bounds,
                               self._gated, self.n)

    def _build(self):
        """The sample's run on the buffers: compiled (``compile=True``) or eager."""
        args = (self._state, self._inputs, self._blocks.table)
        if self.compile:
            step = OnlineStep(None, self.controller, self.identifier_law, self.critic_law,
                              self.dt, self.critic_gate, unrolled=self._written_out, graph=True)
            self._run, self.packaged = compiled_run(self._function(step), args, self._buffer,
                                                    large=not self._written_out)
            return
        function, buffer = self._function(self.step_over(1)), self._buffer

        def run():
            with torch.no_grad():
                buffer.copy_(function(*args))

        self._run = run
