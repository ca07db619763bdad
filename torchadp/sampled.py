"""The controller of a real plant: a measurement every ``dt`` in, the control to hold out."""

from __future__ import annotations

import collections
from typing import Callable, NamedTuple

import numpy as np
import torch

from .controller_state import ControllerState
from .guard import ExcitationMonitor, ExcitationWatch, FaultGuard
from .loggers import Logger, NullLogger
from .reference import check_signal, on_grid, on_times
from .step import AOT_OPTIONS, INDUCTOR_OPTIONS, Packing, out_of_bounds


class Report(NamedTuple):
    """Something the controller met and answered: a late sample, a bad measurement, a fault."""

    step: int  #: the grid sample it concerns
    t: float  #: the time the caller gave
    kind: str  #: 'stale', 'dropout', 'late', 'gap', 'measurement', 'fault' or 'excitation'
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
    Nothing raises inside a call once the controller is built: every report
    is a :class:`Report` in :attr:`reports` (the latest 1000), counted in
    :attr:`counts`, sent to the logger as an event and to ``on_report``.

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
    excitation_watch : ExcitationWatch or None, default ExcitationWatch()
        Checked every ``watch_every`` samples (eigenvalues: kept off most samples).
    logger : Logger, optional
    on_report : callable, optional
        Called with each :class:`Report`, inside the call that met it.
    """

    def __init__(self, controller, identifier_law, critic_law, dt: float, reference: Callable,
                 *, probing: Callable | None = None, critic_gate: float | None = None,
                 guard: FaultGuard | None = FaultGuard(), fallback: Callable | None = None,
                 max_gap: int = 10, compile: bool = False,
                 excitation_watch: ExcitationWatch | None = ExcitationWatch(),
                 watch_every: int = 1000, lookahead: int = 1000, logger: Logger | None = None,
                 on_report: Callable | None = None, carry_over: bool = False):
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
        for name, value in (("fallback", fallback), ("on_report", on_report)):
            if value is not None and not callable(value):
                raise ValueError(f"{name} must be callable or None, got {value!r}")
        ident = controller.identifier
        self.B, self.n, self.m = ident.batch_size, ident.n, ident.m
        self.dtype, self.device = ident.A.dtype, ident.A.device
        self._shape = (self.B, self.n)
        self._numpy_dtype = (torch.empty(0, dtype=self.dtype).numpy().dtype
                             if self.device.type == "cpu" else None)
        if probing is not None:
            check_signal("probing", probing, self.B, self.m, self.dtype, self.device)
        if not carry_over:
            self.warn_on_carry_over()
        self.reference, self.probing, self.guard, self.fallback = reference, probing, guard, \
            fallback
        self.max_gap, self.watch_every, self.lookahead = max_gap, watch_every, lookahead
        self.compile, self.logger, self.on_report = compile, logger or NullLogger(), on_report
        self.watch = excitation_watch
        self.monitor = ExcitationMonitor(excitation_watch, self.B, ident.A)
        like = ident.A
        self._bounds = None if guard is None else (
            guard.bounds({"measurement": self.n}, like),
            guard.bounds({"control": self.m, "C_hat": ident.p * self.n,
                          "W_hat": controller.critic.l}, like))
        self.index = None  # the grid sample last taken
        self.counts = collections.Counter()
        self.reports = collections.deque(maxlen=1000)
        self._dropped = 0  # dropouts reported since the last sample taken
        self._flat = self._packing = self._graph = self._graph_layout = None
        self.packaged = None  # the compiled sample's package, where it runs from one
        self._block, self._table, self._rows = None, None, None

    # -- the real-time call ----------------------------------------------------
    def __call__(self, t: float, y) -> torch.Tensor:
        """The control ``(B, m)`` to hold from ``t`` to the next sample, given the measurement ``y``."""
        i = round(t / self.dt)
        if y is None or self.index is None or i != self.index + 1:
            return self._special(i, t, y)
        flat, out = self._graph(self._flat, self._measurement(y), self._row(i))
        return self._answer(i, t, flat, out)

    def _answer(self, i, t, flat, out):
        m = self.m
        if self._bounds is not None and any(r[m] or r[m + 1] for r in out.tolist()):
            return self._faulty(i, t, flat, out)
        self._flat, self.index, self._dropped = flat, i, 0
        if self._gated:
            self.learning = out[:, -1] > 0
        if self.watch is not None and i % self.watch_every == 0:
            self._watch_excitation(i)
        return out[:, :self.m]

    def _special(self, i, t, y):
        """A call off the common path: the first sample, a dropout, a late or stale sample."""
        if y is None:
            self._dropped += 1
            self._report(i, t, "dropout", "no measurement (dropout): the safe control")
            return self._safe(t)
        y = self._measurement(y)
        if self.index is None or i - self.index > self.max_gap:
            if self._bounds is not None and bool(out_of_bounds((y,), self._bounds[0]).any()):
                self._report(i, t, "measurement", "a measurement non-finite or out of bounds "
                             "before the filters (re)start: the safe control")
                return self._safe(t)
            if self.index is not None:
                self._report(i, t, "gap", f"{i - self.index} samples since the last one taken "
                             f"(more than max_gap = {self.max_gap}): the filters restart")
            before = None if self._flat is None else self._flat
            self.sync()
            self.start(y, *self._ref_parts(i))
            flat = self._pack()
            if self._bounds is not None and before is not None and bool(out_of_bounds(
                    (self.u, *(self.inplace[k] for k in ("C_hat", "W_hat"))),
                    self._bounds[1]).any()):
                self._flat = before
                self._synced = False
                self.sync()
                self._report(i, t, "fault", "the restart would give a non-finite or "
                             "out-of-bound control or estimate: the state kept, the safe control")
                return self._safe(t)
            self._flat, self.index, self._dropped = flat, i, 0
            self._build()
            return self.u
        gap = i - self.index
        if gap <= 0:
            self._report(i, t, "stale", f"a sample at t = {t:.6g} s (grid sample {i}) not "
                         f"after the last one taken ({self.index}): the held control")
            return self._held()
        if gap > self._dropped + 1:
            self._report(i, t, "late", f"a sample {gap} sample intervals after the last one "
                         f"taken: taken over that interval")
        with torch.no_grad():
            flat, out = self._function(self.step_over(gap), False)(self._flat, y, self._row(i))
        return self._answer(i, t, flat, out)

    def _faulty(self, i, t, flat, out):
        """Runs with a bad measurement or step keep their state; they get the safe control."""
        bad_y, bad_step = (out[:, self.m + k] > 0 for k in (0, 1))
        for kind, bad, text in (("measurement", bad_y, "a non-finite or out-of-bound "
                                 "measurement: nothing taken, the safe control"),
                                ("fault", bad_step & ~bad_y, "the sample would give a "
                                 "non-finite or out-of-bound control or estimate: the state "
                                 "kept, the safe control")):
            if bool(bad.any()):
                self._report(i, t, kind, text, runs=torch.nonzero(bad).flatten().tolist())
        good = ~(bad_y | bad_step)
        if bool(good.any()):  # the others go on (the graph kept the bad runs' state)
            self._flat, self.index, self._dropped = flat, i, 0
        else:  # like a dropout: the next sample closes the longer interval
            self._dropped += 1
        safe = self._safe(t)
        return torch.where(good[:, None], out[:, :self.m], safe)

    def _safe(self, t):
        """The fallback policy's control at the last measurement taken, else the held control."""
        if self.fallback is None:
            return self._held()
        last = (torch.zeros(self.B, self.n, dtype=self.dtype, device=self.device)
                if self._flat is None else self._packing.unpack(self._flat)["identifier.x"])
        return self.fallback(t, last)

    def _held(self):
        if self.index is None:
            return torch.zeros(self.B, self.m, dtype=self.dtype, device=self.device)
        return self._packing.unpack(self._flat)["u"]

    # -- reports ---------------------------------------------------------------
    def _report(self, i, t, kind, text, runs=None):
        runs = tuple(range(self.B)) if runs is None else tuple(runs)
        report = Report(i, float(t), kind, runs, f"t = {float(t):.6g} s: {text}")
        self.counts[kind] += 1
        self.reports.append(report)
        self.logger.log_event(f"events/controller_{kind}", report.text, step=max(i, 0))
        if self.on_report is not None:
            self.on_report(report)

    def _watch_excitation(self, i):
        self.sync()
        ranges = {name: None if law is None or law.eigenvalue_range() is None
                  else tuple(v[None] for v in law.eigenvalue_range())
                  for name, law in (("P1", self.identifier_law), ("P2", self.critic_law))}
        learning = None if self.learning is None else self.learning[None]
        for name, step, runs, text in self.monitor.update([i], self.dt, ranges, learning):
            self._report(step, step * self.dt, "excitation", text, runs=runs)

    # -- the state ---------------------------------------------------------------
    @property
    def _gated(self):
        return self.critic_law is not None and self.critic_gate is not None

    def _pack(self):
        """The modules' and laws' state packed into one tensor (the state between samples)."""
        live = ControllerState.live(self)
        self._packing = Packing(live, 1)
        return self._packing.pack(live, self.dtype)

    def live(self) -> dict:
        self.sync()
        return super().live()

    @property
    def _flat(self):
        return self._packed

    @_flat.setter
    def _flat(self, flat):
        self._packed, self._synced = flat, flat is None

    def sync(self) -> None:
        """Write the packed state into the modules and laws (kept packed between samples)."""
        if not self._synced:
            self.put(self._packing.unpack(self._packed))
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
        return {**super().state_dict(), "index": self.index, "counts": dict(self.counts),
                "dropped": self._dropped, **self.monitor.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        super().load_state_dict(state)
        self.index, self._dropped = state["index"], state["dropped"]
        self.counts = collections.Counter(state["counts"])
        self.monitor.load_state_dict(state)
        self._flat = None if self.index is None else self._pack()
        if self.index is not None:
            self._build()

    # -- inputs --------------------------------------------------------------
    def _measurement(self, y) -> torch.Tensor:
        """``y`` as a ``(B, n)`` tensor of the controller's dtype and device."""
        if type(y) is np.ndarray and y.dtype == self._numpy_dtype:  # no copy: the common case
            y = torch.from_numpy(y)
        else:
            y = torch.as_tensor(y, dtype=self.dtype, device=self.device)
        return y if y.shape == self._shape else y.view(self._shape) if y.numel() == \
            self.B * self.n and y.is_contiguous() else y.reshape(self._shape)

    def _row(self, i):
        """The reference, feed-forward and probing of sample ``i``: one ``(width, B)`` row."""
        block = i // self.lookahead
        if block != self._block:
            L = self.lookahead
            ts = torch.arange(block * L, (block + 1) * L, dtype=torch.float64) * self.dt
            ident = self.controller.identifier
            tables = {}
            for name, times in (("ref", ts), ("feedforward", ts + 0.5 * self.dt)):
                parts = on_grid(self.reference, ident.regressor, times, self.B, self.n,
                                self.dtype, self.device)
                tables.update({f"{name}.{k}": v for k, v in enumerate(parts)})
            if self.probing is not None:
                tables["probe"] = on_times(self.probing, ts + 0.5 * self.dt)
            self._rows = Packing(tables, 2)
            self._table, self._block = self._rows.pack(tables, self.dtype), block
        return self._table[i - block * self.lookahead]

    def _ref_parts(self, i):
        row = self._row(i)  # (first: it makes the block's packing)
        parts = {k: v[0] for k, v in self._rows.unpack(row[None]).items()}
        return (tuple(parts[f"ref.{k}"] for k in range(3)),
                tuple(parts[f"feedforward.{k}"] for k in range(3)), parts.get("probe"))

    # -- the sample as one function ------------------------------------------
    def _function(self, step, unrolled):
        """``sample(flat_state, y (B, n), row (width, B)) -> (flat_state, out (B, m + flags))``."""
        packing, rows, bounds, gated = self._packing, self._rows, self._bounds, self._gated

        def sample(flat, y, row):
            state, inputs = packing.unpack(flat), rows.unpack(row[None])
            inputs = {k: v[0] for k, v in inputs.items()}
            ref = tuple(inputs[f"ref.{k}"] for k in range(3))
            feedforward = tuple(inputs[f"feedforward.{k}"] for k in range(3))
            new, out = step.sample(state, y, ref, feedforward, inputs.get("probe"))
            flags = []
            if bounds is not None:
                bad_y = out_of_bounds((y,), bounds[0])
                bad_step = out_of_bounds((new["u"], new["C_hat"], new["W_hat"]), bounds[1])
                keep = (bad_y | bad_step)[:, None]
                new = {k: torch.where(keep.view(-1, *([1] * (v.ndim - 1))), state[k], v)
                       for k, v in new.items()}
                flags = [bad_y, bad_step]
            if gated:
                flags.append(out["learning"])
            columns = [new["u"]] + [f.to(y.dtype)[:, None] for f in flags]
            return packing.pack(new, flat.dtype), torch.cat(columns, dim=1)

        return sample

    def _build(self):
        """The sample's graph for the packed state: compiled (``compile=True``) or eager."""
        if self._graph is not None and self._graph_layout == self._packing.slices:
            return
        self._graph_layout = self._packing.slices
        row = self._row(self.index + 1).clone()  # (first: it makes the block's packing)
        eager = self._function(self.step_over(1), False)
        if not self.compile:
            def graph(*args):
                with torch.no_grad():
                    return eager(*args)
            self._graph = graph
            return
        from . import aot
        from .step import OnlineStep

        step = OnlineStep(None, self.controller, self.identifier_law, self.critic_law, self.dt,
                          self.critic_gate, unrolled=True)
        function = self._function(step, True)
        args = (self._flat, torch.zeros(self.B, self.n, dtype=self.dtype, device=self.device),
                row)
        built = None
        if self.device.type == "cpu":
            built = aot.packaged(function, function, args, args, AOT_OPTIONS,
                                 key={"sampled": 1})
        if built is not None:
            self._graph, self.packaged = built
        else:
            options = INDUCTOR_OPTIONS if self.device.type == "cpu" else {}
            compiled = torch.compile(function, fullgraph=True, dynamic=False,
                                     options={k: v for k, v in options.items()
                                              if k != "unsafe_marked_cacheable_functions"})

            def graph(*args):
                with torch.no_grad():
                    return compiled(*args)
            self._graph = graph

