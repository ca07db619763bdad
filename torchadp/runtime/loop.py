"""The online loop: plant, identifier, critic and control learning together."""

from __future__ import annotations

import contextlib
import functools
import math
import time
from pathlib import Path
from typing import Callable

import torch

from .. import compile as compiling
from ..compile import packages as aot
from ..improvement import PolicyImprovement
from ..model.tracking import TrackingController
from ..monitor.charts import RunLog
from ..monitor.guard import SIGNALS, ExcitationMonitor, ExcitationWatch, FaultGuard
from ..monitor.loggers import Logger, NullLogger
from ..optim import AdaptiveLaw
from ..optim.base import eigenvalue_range
from ..utils import threads as _threads
from ..utils.eigen import smallest_eigenvalues
from ..utils import validation as check
from .bookkeeping import Bookkeeping
from .chunked import ChunkRunner
from .controller_state import ControllerState
from .fault_handling import FaultHandling
from .loop_options import check_loop_options
from .loop_state import CheckpointState
from .recorder import Recorder, Trajectory
from .simulator import SimulatedPlant
from .step import OnlineStep, out_of_bounds, solves_written_out

__all__ = ["OnlineLoop", "Trajectory", "simulate"]

#: with compile='auto', runs shorter than this stay eager (a compile, even from
#: the disk cache, costs seconds; an eager step 0.5 to 0.7 ms)
COMPILE_MIN_STEPS = 10_000
#: records of excitation matrices with more rows than this have their eigenvalue solves
#: (O(p^3) each: 1.3 ms at p = 200 here, 2,000 of them in a 20 s run recording every 10
#: samples) off the loop's thread: beside the next chunk where only the recorder reads
#: them, else shared among the cores while the loop waits (OnlineLoop._records_ranges)
SPLIT_RANGES_ABOVE = 32


def records_ranges(P: torch.Tensor, threads="auto"):
    """:func:`eigenvalue_range` of records' ``P (R, B, p, p)``: with more than
    :data:`SPLIT_RANGES_ABOVE` rows, the records shared among the process's cores
    (``threads`` as :class:`OnlineLoop` takes it), the caller waiting for them."""
    count = _threads.workers(threads, P.shape[0]) if P.shape[-1] > SPLIT_RANGES_ABOVE else 1
    if count == 1:
        return eigenvalue_range(P)
    parts = _threads.in_parallel([functools.partial(eigenvalue_range, part)
                                  for part in P.tensor_split(count)])
    return tuple(torch.cat(values) for values in zip(*parts))


def _wants_compile(compile, steps, off_trajectory=None) -> bool:
    if compile not in (True, False, "auto"):
        raise ValueError(f"compile must be True, False or 'auto', got {compile!r}")
    if off_trajectory is not None:  # its points' Jacobians: the chunk is not built for them
        if compile is True:
            raise ValueError("compile=True is not available with a critic law's off_trajectory "
                             "samples (use compile=False or 'auto')")
        return False
    if compile is True:
        compiling.check_supported("compile=True")
    return compile is True or (compile == "auto" and compiling.supported()
                               and steps >= COMPILE_MIN_STEPS)


class OnlineLoop(CheckpointState, Bookkeeping, FaultHandling):
    """Plant, identifier, critic and control learning together, from ``t = 0`` to ``T``.

    The controller is sampled every ``dt``: at each sample the (noisy)
    measurement updates the identifier's filters (4), the identifier law (7)
    updates ``C_hat``, the critic law (38) takes the HJB sample (33) of the
    control (29) with the new ``C_hat`` and the new ``W_hat`` (the sample
    depends on ``W_hat`` through ``ue``: a predictor step gives ``W_hat`` at
    the sample, a corrector step takes the sample with it), and the plant (true
    dynamics, RK4) moves on with the control held. The held control is the
    continuous one at the middle of the hold interval: the steady-state
    feed-forward (18) and the probing are evaluated there, and the feedback at
    the error the identified dynamics predict there, so it matches the
    continuous control to ``O(dt^2)`` (at the sample it would lag by
    ``dt/2``). All ``B`` runs go together along the batch dimension.

    The loop composes its roles: the plant's integration and the signals on
    the grid (:class:`~torchadp.runtime.simulator.SimulatedPlant`), the controller's
    state and samples (:class:`~torchadp.runtime.controller_state.ControllerState`,
    which :class:`~torchadp.SampledController`, the object a real plant uses,
    is built on: the simulated and the real loop take samples through the
    same code), the
    compiled chunks (:class:`~torchadp.runtime.chunked.ChunkRunner`), the recorder
    (:class:`~torchadp.runtime.recorder.Recorder`), the fault guard and the
    excitation watch (:mod:`torchadp.monitor.guard`) and the logging
    (:class:`~torchadp.monitor.charts.RunLog`).

    The whole online state (step, plant state, control, filters, ``P``/``Q``,
    estimates, law states, recorded signals; a noise source's own
    ``state_dict`` if it has one) is :meth:`state_dict`; :meth:`load_state_dict` on a loop built with the same
    arguments continues it exactly. With ``checkpoint_path`` the loop saves
    it atomically every ``checkpoint_every`` simulated seconds, on
    ``KeyboardInterrupt`` and on a fault.

    Parameters
    ----------
    plant : callable
        True dynamics ``(x (B, n), u (B, m)) -> x_dot (B, n)``; unknown to the
        controller.
    controller : TrackingController
    identifier_law, critic_law : AdaptiveLaw or None
        Laws on ``controller.identifier.C_hat`` and ``controller.critic.W_hat``
        (:class:`~torchadp.optim.ParameterEstimationError`, the paper's, or a
        baseline of :mod:`torchadp.optim`); None freezes that estimate.
    x0 : array-like (n,) or (B, n)
        Initial true state.
    T, dt : float
        Horizon and sample step (> 0).
    reference : callable
        ``t (K,) -> (xd, xd_dot)``, each ``(K, n)`` or ``(K, B, n)``; evaluated
        once on the whole time grid.
    measurement_noise : callable, optional
        ``t -> (B, n)`` added to the measured state (see :class:`HeldUniformNoise`).
    probing : callable, optional
        ``t -> (B, m)`` added to the applied control; held over each
        interval at its value at the interval's middle.
    critic_gate : float, optional
        If given, a run's critic weights move only while the identifier's
        online error bound ``||M1||_F / lambda_min(P1)``
        (:meth:`ParameterEstimationError.error_bound`, Remark 3) is below it, so
        the critic does not learn the HJB relation (33) through a model that is
        still far off; while it is closed, the critic's ``P2``, ``Q2`` are held
        at zero, so they start when learning does. None: learn from the start
        (the paper).
    logger : Logger, optional
        Receives the signals of the runs in ``log_runs`` every ``log_every`` steps.
    record_every : int, default 10
        Steps between the samples kept in the returned :class:`Trajectory`.
    truth : dict, optional
        ``{'C': (p, n), 'W': (l,)}`` true values, logged beside the estimates at
        every logged step: as ``C_true``/``W_true`` tags, and under the
        estimates' own tags to ``logger.beside('truth')`` (with TensorBoard, a
        second run drawn in its own colour in the estimates' charts).
    compile : bool or 'auto', default False
        ``True``: run the steps in compiled chunks of ``chunk_steps`` samples,
        each one graph (:class:`torchadp.runtime.step.CompiledChunk`), with the
        recording, logging, excitation watch and checkpoints between chunks.
        The fault guard's flags are computed inside the chunk; on a fault the
        chunk is replayed eagerly from its start, so the fault is reported at
        its exact step (once a run is masked, the loop goes on eagerly). On
        CPU the first chunk of a new shape is exported and built into a
        package stored for later processes (:mod:`torchadp.aot`; about 15 s
        for the paper's example), which load it in milliseconds; elsewhere,
        or with packages off, it is compiled by ``torch.compile`` in each
        process. With ``p``, ``l``, ``m`` at most
        :data:`~torchadp.runtime.step.COMPILE_MAX_FEATURES` the chunk's solves
        are written out (an input gain ``g(x)``'s too);
        above, the chunk calls ``torch.linalg``'s solves and takes the laws'
        Krylov steps as the eager loop does, in SIMD C++ (a 32-state linear
        plant, ``l = 528``: about 3 times the eager loop's samples a second
        where the critic learns; its package takes a minute or two to build).
        ``'auto'``: compiled for runs of at least :data:`COMPILE_MIN_STEPS`
        steps, at any size, else eager; a package not stored yet (a first run) is built in a
        background process (:func:`torchadp.aot.build_later`, on Linux) while
        the samples run eagerly, and the chunks run compiled from the first
        one after it is there: a short first run is an eager one, a long one
        turns compiled mid-way, and a later process loads the package.
        ``Trajectory.extra['compiled_from_s']`` says from when (None: eager
        throughout).
    chunk_steps : int, optional
        Samples per compiled chunk; default: up to 5000
        (:data:`torchadp.runtime.chunked.CHUNK_MAX_STEPS`), fewer for large
        batches, so a chunk's records stay under about 32 MB, and where it can
        (not below half that) a length that divides the checkpoint period or
        the run, so that no chunk ends early (that takes a second graph).
    guard : FaultGuard or None, default FaultGuard()
        Fault checks every step; None turns them off.
    excitation_watch : ExcitationWatch or None, default ExcitationWatch()
    checkpoint_path : path, optional
        Where checkpoints go.
    checkpoint_every : float, optional
        Simulated seconds between checkpoints (needs ``checkpoint_path``).
    metadata : dict, optional
        Saved with every checkpoint as ``'metadata'`` (e.g. the settings that
        rebuild the loop).
    threads : 'auto', int or None, default 'auto'
        Eagerly: intra-op threads while :meth:`run` runs (the previous count
        is put back after). ``'auto'``: one thread below 2048 runs, where a
        step is a few hundred small operations and a second thread gains
        nothing (on a loaded machine it costs many times over); torch's own
        setting from 2048 runs on. An integer: that many. None: torch's
        setting, untouched. Compiled: one intra-op thread, and the chunks run
        the batch in :attr:`tiles` threads, each on an equal slice of the runs
        (``'auto'``: one per core, at most one per 512 runs; an integer: that
        many; both lowered to a divisor of the batch); None: one tile, with
        torch's threads inside the chunk's kernels.
    carry_over : bool, default False
        The loop starts from the modules' and laws' current state. When they
        come from an earlier run (a law holding ``P``, ``Q``, or ``C_hat``,
        ``W_hat`` away from ``C0``, ``W0``), that state carries over into this
        run; the loop warns unless ``carry_over=True`` says it is meant. For a
        fresh run call ``controller.reset()`` and ``reset()`` on each law.
    progress : bool, default False
        Show a progress bar (``tqdm``, on stderr) while :meth:`run` runs; it
        appears only once a run has taken 2 s, and goes when the run ends.
    policy_improvement : PolicyImprovement, optional
        Improves ``W_hat`` every ``policy_improvement.every`` simulated seconds
        (:meth:`~torchadp.improvement.PolicyImprovement.improve`, between
        samples; compiled chunks end there), from the reference's coming
        windows and the largest tracking error ``|e|`` each run has had so far
        (its recorded samples, :attr:`error_scale`). Its record of what it did
        goes to ``Trajectory.extra['improvements']``; ``critic/J_hat`` (the
        cost of the policy in use, through the model) and ``critic/improved``
        to the logger. It may go with a critic law or alone
        (``critic_law=None``).
    """

    def __init__(self, plant: Callable, controller: TrackingController,
                 identifier_law: AdaptiveLaw | None,
                 critic_law: AdaptiveLaw | None, x0, T: float, dt: float,
                 reference: Callable, *, measurement_noise: Callable | None = None,
                 probing: Callable | None = None, critic_gate: float | None = None,
                 logger: Logger | None = None, log_every: int = 100, log_runs=(0,),
                 record_every: int = 10, truth: dict | None = None, compile=False,
                 chunk_steps: int | None = None,
                 guard: FaultGuard | None = FaultGuard(),
                 excitation_watch: ExcitationWatch | None = ExcitationWatch(),
                 checkpoint_path=None, checkpoint_every: float | None = None,
                 metadata: dict | None = None, threads="auto", carry_over: bool = False,
                 progress: bool = False, policy_improvement: PolicyImprovement | None = None,
                 callback: Callable | None = None, callback_every: float = 1.0):
        self.sampled = ControllerState(controller, identifier_law, critic_law, dt, critic_gate)
        ident, critic = controller.identifier, controller.critic
        self.T = check.positive_float("T", T)
        self.dt = dt = self.sampled.dt
        check_loop_options(ident, identifier_law, dt, log_every=log_every,
                           record_every=record_every, policy_improvement=policy_improvement,
                           checkpoint_every=checkpoint_every, checkpoint_path=checkpoint_path,
                           guard=guard, excitation_watch=excitation_watch, progress=progress,
                           callback=callback, callback_every=callback_every)
        B, n, m, p, l = ident.batch_size, ident.n, ident.m, ident.p, critic.l
        self.threads, self.tiles = _threads.choose(threads, B), 1
        self._thread_setting = threads  # (the records' eigenvalue solves share the cores too)
        self._ranges_later = []  # (name, steps, Future): see _records_ranges
        self._eigen_starts = {}  # name: the last record's WarmStart (see _records_ranges)
        if not carry_over:
            self.sampled.warn_on_carry_over(policy_improvement)
        self.N = N = max(1, round(self.T / dt))
        self.sim = SimulatedPlant(plant, x0, N, dt, reference, measurement_noise, probing, ident)
        device = self.sim.x.device
        self.controller, self.metadata = controller, dict(metadata or {})
        self.identifier_law, self.critic_law = identifier_law, critic_law
        self.measurement_noise, self.probing = measurement_noise, probing
        self.critic_gate, self.guard, self.watch = critic_gate, guard, excitation_watch
        self.logger = logger or NullLogger()
        self.log_every, self.record_every = log_every, record_every
        self.truth = {k: torch.as_tensor(v) for k, v in (truth or {}).items()}
        self.log = RunLog(self.logger, log_runs, B, self.truth, log_every, dt)
        self.checkpoint_path = None if checkpoint_path is None else Path(checkpoint_path)
        self.checkpoint_steps = (None if checkpoint_every is None
                                 else max(1, round(checkpoint_every / dt)))
        self.improvement, self.reference = policy_improvement, reference
        self.improve_steps = (None if policy_improvement is None
                              else max(1, round(policy_improvement.every / dt)))
        self.callback = callback
        self.callback_steps = max(1, round(callback_every / dt))
        self.recorder = Recorder(self.sim.ts, record_every, dict(B=B, n=n, m=m, p=p, l=l),
                                 self.sim.x, track_error=policy_improvement is not None)
        self.step = -1  # the last sample taken
        self.wall_s = 0.0
        self.masked = {}  # run -> (step, time, signal)
        self.alive = torch.ones(B, dtype=torch.bool, device=device)
        self._all_alive = True
        self.monitor = ExcitationMonitor(excitation_watch, B, self.sim.x)
        # the buffers that keep the last good values of what a sample changes in place
        self._good_copies = {k: v.clone() for k, v in self.sampled.inplace.items()}
        self._good, self._good_step = None, -1
        self._started = None
        widths = dict(zip(SIGNALS, (n, n, m, p * n, l)))
        self._bounds = None if guard is None else guard.bounds(widths, self.sim.x)
        self.runner = self._chunk_step = None
        if _wants_compile(compile, N, getattr(critic_law, "off_trajectory", None)):
            self._chunk_step = OnlineStep(plant, controller, identifier_law, critic_law, dt,
                                          critic_gate, bounds=self._bounds,
                                          unrolled=solves_written_out(p, l, m),
                                          diagnose=self.log.active, graph=True)
            if device.type == "cpu":
                self.tiles = _threads.tiles(threads, B)
                if threads is not None:  # the tiles' threads, not OpenMP's inside the kernels
                    self.threads = 1
            periods = [k for k in (self.checkpoint_steps, self.improve_steps,
                                   callback and self.callback_steps) if k]
            self.runner = ChunkRunner.of_loop(self._chunk_step, chunk_steps, periods, N,
                                              self.log.active and log_every, record_every,
                                              self.tiles, fall_back=compile == "auto")
        self.progress, self._bar = progress, None

    # -- the roles' state, as the loop's ------------------------------------
    x = property(lambda self: self.sim.x, doc="The plant's true state, ``(B, n)``.")
    u = property(lambda self: self.sampled.u, doc="The control held, ``(B, m)``.")
    rec = property(lambda self: self.recorder.trajectory, doc="The recorded :class:`Trajectory`.")
    error_scale = property(lambda self: self.recorder.error_scale,
                           doc="The largest recorded tracking error ``|e|`` of each run, ``(B,)``.")
    time = property(lambda self: max(self.step, 0) * self.dt,
                    doc="The simulated time of the last sample taken, in s.")
    _chunk = property(lambda self: None if self.runner is None else self.runner.chunk)
    _part_chunk = property(lambda self: None if self.runner is None else self.runner.part)
    _chunk_steps = property(lambda self: None if self.runner is None else self.runner.K)

    @property
    def plant(self) -> Callable:
        """The true dynamics the loop integrates (may be swapped between runs)."""
        return self.sim.dynamics

    @plant.setter
    def plant(self, dynamics: Callable):
        self.sim.dynamics = dynamics
        if self._chunk_step is not None:
            self._chunk_step.plant = dynamics

    def recorded(self) -> Trajectory:
        """A copy of the :class:`Trajectory` recorded so far (its samples up to :attr:`time`)."""
        self._book_ranges()
        part = self.rec.trimmed(self._records_taken)
        part.steps, part.wall_s = max(self.step, 0), self._wall()
        return part

    def _chunk_inputs(self, first, count):
        return self.sim.chunk_inputs(first, count, self.runner.K)

    # -- the loop --------------------------------------------------------------
    def run(self) -> Trajectory:
        """Run from where the loop is to ``T``; returns the recorded :class:`Trajectory`."""
        # the packages asked for in the background are built after the run, not beside it
        with _threads.intra_op(self.threads), _progress_bar(self), aot.deferred():
            return self._run()

    def _run(self) -> Trajectory:
        start = self._started = time.perf_counter()
        try:
            # inference_mode has less per-operation overhead than no_grad (half an eager
            # step's cost); compiled chunks measured slower under it at large batches and
            # run under no_grad (_run_chunk)
            with torch.inference_mode():
                if self.step < 0:
                    noise, probe, ref, ff = self.sim.inputs(0)
                    xm = self.x if noise is None else self.x + noise
                    self.sampled.start(xm, ref, ff, probe)
                    ident = self.controller.identifier
                    self.log.start(ident.p, ident.n, self.controller.critic.l,  # (now: the
                                   self.sampled.step_over(1).diagnostics(self._live()),  # laws
                                   self.improvement is not None)  # have their first samples)
                    self._after_step(0, xm, None)
                    if self._chunk is not None and self.improvement is not None:
                        # its package builds beside the chunk's, not after it (a first run)
                        with torch.inference_mode(False):
                            self.improvement.prepare(self.controller, self.reference)
                i = self.step + 1
                while i <= self.N:
                    last = self._chunk_end(i)
                    if last is None or not self._run_chunk(i, last):
                        # eager, or a chunk whose package is being built, or replaying a
                        # chunk with a fault: the guard finds its step
                        for j in range(i, (last or i) + 1):
                            self._eager_step(j)
                        last = last or i
                    if "first_step_s" not in self.rec.extra:  # a compile happens here
                        self.rec.extra["first_step_s"] = time.perf_counter() - start
                    i = last + 1
        except KeyboardInterrupt:
            # the interrupt may land mid-step: save the last complete one
            if self.checkpoint_path is not None and self._good is not None:
                self._put(self._good)
                self.step = self._good_step
                self.save_checkpoint()
            self.logger.flush()
            raise
        finally:
            self._book_ranges()
            self.wall_s += time.perf_counter() - start
            self._started = None
            self._leave_inference()
        self.rec.steps, self.rec.wall_s = self.N, self.wall_s
        self.rec.extra.update(masked=dict(self.masked), chunk_threads=self.tiles,
                              compiled_from_s=None if self.runner is None
                              or self.runner.compiled_from is None
                              else self.runner.compiled_from * self.dt)
        if self.improvement is not None:
            self.rec.extra["improvements"] = self.improvement.history
        return self.rec

    def _eager_step(self, i):
        """Sample ``i``: the plant moves over the hold interval, the controller samples it."""
        noise, probe, ref, feedforward = self.sim.inputs(i)
        x, xm = self.sim.move(self.u, noise)
        self.sampled.take(xm, ref, feedforward, probe)
        bad = None if self._bounds is None else out_of_bounds(
            (x, xm, self.u, *(self.sampled.inplace[k] for k in ("C_hat", "W_hat"))),
            self._bounds)
        self._after_step(i, xm, bad)

    def _chunk_end(self, i):
        """The last sample of the compiled chunk that starts at ``i``; None: go eager."""
        return self.runner.end(i) if self.runner is not None and self._all_alive else None

    def _run_chunk(self, first, last) -> bool:
        """Samples ``first .. last`` in one compiled graph; False (nothing changed) on a fault."""
        # the state packed into one new tensor: no graph input aliases the modules'
        with torch.inference_mode(False), torch.no_grad():
            done = self.runner.run(first, last, self._live(),
                                   self._chunk_inputs(first, last - first + 1))
        if done is None:
            return False
        new, ys = done
        self._put(new)
        # the samples booked: the recorder's and the logger's (multiples of their periods)
        periods = {self.record_every, *([self.log.every] if self.log.active else [])}
        steps = sorted({i for k in periods for i in range(-(-first // k) * k, last + 1, k)})
        stride = (self._chunk if last - first + 1 == self.runner.K else self._part_chunk).stride
        if "learning" in ys:  # record r is of sample first + (r + 1) stride - 1; a copy: a
            # compiled graph's outputs may be its thread's, written again by its next call
            self.sampled.learning = ys["learning"][(last - first + 1) // stride - 1].clone()
        if steps:
            idx = torch.tensor([(i - first + 1) // stride - 1 for i in steps],
                               device=self.x.device)
            self._book_ranges()  # the previous chunk's: one chunk's solves beside the loop
            ranges = {name: self._records_ranges(name, steps, ys[name][idx]) if name in ys
                      else None for name in ("P1", "P2")}
            diagnostics = {k: ys[k][idx] for k in ys
                           if k.endswith("_residual") or k == "identifier_M"}
            self._book(steps, ys["x"][idx], ys["u"][idx], ys["C_hat"][idx], ys["W_hat"][idx],
                       ranges, ys["learning"][idx] if "learning" in ys else None, diagnostics)
        self._done_through(last)
        return True

    def _records_ranges(self, name, steps, P):
        """``(lambda_min, lambda_max)`` of the records' excitation matrices ``P (R, B, p, p)``.

        Where only the recorder reads them (no excitation watch, no logger) and
        they are large (:data:`SPLIT_RANGES_ABOVE`), ``lambda_min`` alone is
        solved beside the next chunk (:func:`torchadp.utils.threads.beside`),
        each record warm-started from the one before
        (:func:`torchadp.utils.eigen.smallest_eigenvalues`: within ``1e-10`` of
        itself or ``4 eps ||P||_F``, at a third of ``eigvalsh``'s cost at ``p =
        264``; torch's Cholesky and QR release the GIL), and booked when that
        chunk ends or the records are read (:meth:`_book_ranges`), NaN
        placeholders meanwhile. Else now, by ``eigvalsh``
        (:func:`records_ranges`). (LAPACK's ``?syevr`` for ``lambda_min`` alone
        takes 1.7 ms at ``p = 264`` against ``eigvalsh``'s 4.1, but scipy's
        wrapper holds the GIL: the converse row took 1,104 samples a second so
        against 1,268.)
        """
        if self.watch is not None or self.log.active or P.shape[-1] <= SPLIT_RANGES_ABOVE:
            return records_ranges(P, self._thread_setting)
        self._ranges_later.append((name, steps, _threads.beside(
            functools.partial(smallest_eigenvalues, P, self._eigen_starts.get(name)))))
        placeholder = P.new_full(P.shape[:2], math.nan)
        return placeholder, placeholder

    def _book_ranges(self):
        """Book the records' ``lambda_min`` solved beside the loop (:meth:`_records_ranges`),
        and keep each name's warm start for its next chunk's."""
        later, self._ranges_later = self._ranges_later, []
        for name, steps, future in later:
            lam, self._eigen_starts[name] = future.result()
            self.recorder.book_excitation(name, steps, lam)

    def _after_step(self, i, xm, bad):
        if self.guard is not None:
            self._guard(i, xm, bad)
        self._book_current(i)
        self._done_through(i)

    def _done_through(self, i):
        """Samples up to ``i`` are taken and booked: the good state, and a checkpoint if due."""
        self.step = i
        if self._bar is not None and (i - self._bar.n >= 200 or i == self.N):
            self._bar.update(i - self._bar.n)
        if self.improve_steps and i > 0 and i % self.improve_steps == 0:
            self._improve(i)
        self._keep_good()
        if self.checkpoint_steps and i > 0 and i % self.checkpoint_steps == 0:
            self.save_checkpoint()
        if self.callback is not None and i > 0 and i % self.callback_steps == 0:
            self._book_ranges()  # (the callback may read the records)
            self.callback(self)

    def _improve(self, i):
        """The policy improvement after sample ``i``; logs the policy's cost through the model."""
        started = time.perf_counter()
        with torch.inference_mode(False):  # its rollouts need autograd
            improvement = self.improvement
            calls = len(improvement.history)
            taken = improvement.improve(self.controller, self.identifier_law, i * self.dt,
                                        self.reference, self.error_scale.clone(),
                                        among=None if self._all_alive else self.alive)
            self.rec.extra["improvement_s"] = (self.rec.extra.get("improvement_s", 0.0)
                                               + time.perf_counter() - started)
            if self.log.active and len(improvement.history) > calls:
                self.log.improvement(i, improvement.history[-1], taken)


@contextlib.contextmanager
def _progress_bar(loop):
    if not loop.progress:
        yield
        return
    from tqdm import tqdm

    with tqdm(total=loop.N, initial=max(loop.step, 0), unit="step", delay=2.0, leave=False,
              desc="torchadp", mininterval=0.5) as loop._bar:
        try:
            yield
        finally:
            loop._bar = None


def simulate(plant: Callable, controller: TrackingController,
             identifier_law: AdaptiveLaw | None,
             critic_law: AdaptiveLaw | None,
             x0, T: float, dt: float, reference: Callable, **options) -> Trajectory:
    """Run an :class:`OnlineLoop` from ``t = 0`` to ``T`` and return its :class:`Trajectory`.

    Takes the arguments of :class:`OnlineLoop` (the keyword ones as
    ``options``).
    """
    return OnlineLoop(plant, controller, identifier_law, critic_law, x0, T, dt, reference,
                      **options).run()
