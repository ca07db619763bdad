"""The online loop: plant, identifier, critic and control learning together."""

from __future__ import annotations

import contextlib
import math
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import torch

from . import _threads
from . import _validation as check
from .charts import _charts, _metrics, _truth_metrics
from .checkpoint import save_atomic
from .guard import Divergence, ExcitationWarning, ExcitationWatch, FaultGuard
from .improvement import PolicyImprovement
from .loggers import Logger, NullLogger
from .optim import AdaptiveLaw, ParameterEstimationError
from .optim.base import EIGENVALUE_KEYS, eigenvalue_range
from .step import CompiledChunk, OnlineStep
from .tracking import TrackingController


@dataclass
class Trajectory:
    """Signals recorded every ``record_every`` steps (time first, then batch).

    ``t (K,)``, ``x``, ``xd``, ``e`` ``(K, B, n)`` (true state, not the
    measurement), ``u (K, B, m)``, ``C_hat (K, B, p, n)``, ``W_hat (K, B, l)``,
    ``excitation_identifier``, ``excitation_critic`` ``(K, B)`` (``lambda_min``
    of ``P1``, ``P2``), plus ``steps`` and ``wall_s`` of the run; ``extra``
    holds ``'masked'`` (run -> (step, time, signal)) and ``'first_step_s'``.
    """

    t: torch.Tensor
    x: torch.Tensor
    xd: torch.Tensor
    u: torch.Tensor
    C_hat: torch.Tensor
    W_hat: torch.Tensor
    excitation_identifier: torch.Tensor
    excitation_critic: torch.Tensor
    steps: int = 0
    wall_s: float = 0.0
    extra: dict = field(default_factory=dict)

    @property
    def e(self) -> torch.Tensor:
        """The tracking error ``x - xd``, ``(K, B, n)``."""
        return self.x - self.xd

    def trimmed(self, samples: int) -> "Trajectory":
        """A copy holding the first ``samples`` recorded samples only."""
        cut = {name: value[:samples].clone() for name, value in vars(self).items()
               if isinstance(value, torch.Tensor)}
        return Trajectory(**cut, steps=self.steps, wall_s=self.wall_s, extra=dict(self.extra))


def _reference_on(reference, regressor, ts, B, n, dtype, device):
    """``xd``, ``xd'`` and ``f(xd)`` on the time grid ``ts``, each ``(K, B, .)``.

    Evaluated once for the whole run: the reference is known in advance, and
    one vectorised call costs less than one per step.
    """
    K = ts.shape[0]
    how = (f"reference must be vectorised over time: it takes the whole grid t of shape ({K},) "
           f"(the sample times, and again the mid-interval times t + dt/2) and returns "
           f"(xd, xd_dot), each ({K}, {n}) or ({K}, {B}, {n})")
    try:
        out = reference(ts.to(dtype=dtype, device=device))
        xd, xd_dot = out
    except (TypeError, ValueError, RuntimeError, IndexError) as err:
        raise ValueError(f"{how}; calling it on such a grid failed: "
                         f"{type(err).__name__}: {err}") from err
    for name, r in (("xd", xd), ("xd_dot", xd_dot)):
        if not isinstance(r, torch.Tensor) or r.shape not in ((K, n), (K, B, n)):
            raise ValueError(f"{how}; its {name} has shape {tuple(getattr(r, 'shape', ()))}")
    f_xd = regressor(xd.to(dtype).reshape(-1, n)).reshape(*xd.shape[:-1], -1)
    return tuple(r.to(dtype).unsqueeze(1).expand(K, B, r.shape[-1]) if r.ndim == 2
                 else r.to(dtype) for r in (xd, xd_dot, f_xd))


_SIGNALS = ("state", "measurement", "control", "C_hat", "W_hat")


#: the compiled chunk writes its solves out elementwise: for p, l, m up to this
COMPILE_MAX_FEATURES = 16
#: with compile='auto', runs shorter than this stay eager (a compile, even from
#: the disk cache, costs seconds; an eager step 0.5 to 0.7 ms)
COMPILE_MIN_STEPS = 10_000
#: a chunk's records are kept under this many numbers
_CHUNK_RECORD_NUMBERS = 4_000_000


def _wants_compile(compile, steps, p, l, m=1, off_trajectory=None) -> bool:
    if compile not in (True, False, "auto"):
        raise ValueError(f"compile must be True, False or 'auto', got {compile!r}")
    if off_trajectory is not None:  # its points' Jacobians: the chunk is not built for them
        if compile is True:
            raise ValueError("compile=True is not available with a critic law's off_trajectory "
                             "samples (use compile=False or 'auto')")
        return False
    small = max(p, l, m) <= COMPILE_MAX_FEATURES
    if compile is True and not small:
        raise ValueError(f"compile=True needs at most {COMPILE_MAX_FEATURES} regressor and "
                         f"critic features and inputs, got p = {p}, l = {l}, m = {m}")
    return compile is True or (compile == "auto" and small and steps >= COMPILE_MIN_STEPS)


def _chunk_steps(chunk_steps, B, ident, critic, record_every, checkpoint_steps, N,
                 record_stride=1) -> int:
    if chunk_steps is not None:
        if isinstance(chunk_steps, bool) or not isinstance(chunk_steps, int) or chunk_steps < 1:
            raise ValueError(f"chunk_steps must be a positive integer, got {chunk_steps!r}")
        return chunk_steps
    n, m, p, l = ident.n, ident.m, ident.p, critic.l
    per_record = B * (n + m + p * n + l + p * p + l * l + 2)  # every record_stride-th sample
    steps = max(1, min(1000, _CHUNK_RECORD_NUMBERS * record_stride // per_record))
    steps = max(record_every, steps // record_every * record_every)
    if checkpoint_steps:  # whole chunks between checkpoints: the faster, unmasked graph
        fits = [k for k in range(steps, 0, -1)
                if checkpoint_steps % k == 0 and k % record_every == 0]
        if fits:
            return fits[0]
    # and over the run, where a chunk not much shorter does it: one that ends early
    # needs a second graph, so a second compile
    fits = [k for k in range(steps, steps // 2, -1) if N % k == 0 and k % record_every == 0]
    return fits[0] if fits else steps


def _rows(table, idx):
    """``table[idx]`` of a ``(K, B, .)`` time table, as ``(len(idx), 1, .)`` if shared by all runs."""
    return table[idx, :1] if table.shape[1] > 1 and table.stride(1) == 0 else table[idx]


def _warn_on_carry_over(ident, critic, identifier_law, critic_law, improvement=None):
    carried = [f"{name}'s P, Q" for name, law in (("identifier_law", identifier_law),
                                                  ("critic_law", critic_law))
               if law is not None and law.stepped]
    if improvement is not None and improvement.C_last is not None:
        carried.append("policy_improvement's record")
    carried += [f"{name} (not {start})" for name, value, start, initial in (
        ("C_hat", ident.C_hat, "C0", ident.C0), ("W_hat", critic.W_hat, "W0", critic.W0))
        if not torch.equal(value, initial)]
    if carried:
        warnings.warn(f"this loop starts from an earlier run's state: {', '.join(carried)} carry "
                      f"over. For a fresh run call controller.reset() and reset() on each law "
                      f"(and on the policy improvement); "
                      f"to continue on purpose pass carry_over=True", UserWarning, stacklevel=3)


class OnlineLoop:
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
        each one graph (:class:`torchadp.step.CompiledChunk`), with the
        recording, logging, excitation watch and checkpoints between chunks.
        The fault guard's flags are computed inside the chunk; on a fault the
        chunk is replayed eagerly from its start, so the fault is reported at
        its exact step (once a run is masked, the loop goes on eagerly). On
        CPU the first chunk of a new shape is exported and built into a
        package stored for later processes (:mod:`torchadp.aot`; about 15 s
        for the paper's example), which load it in milliseconds; elsewhere,
        or with packages off, it is compiled by ``torch.compile`` in each
        process. Needs ``p``, ``l``, ``m`` at most
        :data:`COMPILE_MAX_FEATURES` (the chunk's solves are written out; an
        input gain ``g(x)`` too). ``'auto'``: compiled for runs of at least
        :data:`COMPILE_MIN_STEPS` steps where that is possible, else eager.
    chunk_steps : int, optional
        Samples per compiled chunk; default: up to 1000, fewer for large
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
                 progress: bool = False, policy_improvement: PolicyImprovement | None = None):
        if not isinstance(controller, TrackingController):
            raise ValueError(f"controller must be a TrackingController, got "
                             f"{type(controller).__name__}")
        ident, critic = controller.identifier, controller.critic
        self.T = check.positive_float("T", T)
        self.dt = dt = check.positive_float("dt", dt)
        for name, every in (("log_every", log_every), ("record_every", record_every)):
            if isinstance(every, bool) or not isinstance(every, int) or every < 1:
                raise ValueError(f"{name} must be a positive integer, got {every!r}")
        for name, law, param in (("identifier_law", identifier_law, ident.C_hat),
                                 ("critic_law", critic_law, critic.W_hat)):
            if law is not None and not isinstance(law, AdaptiveLaw):
                raise ValueError(f"{name} must be an AdaptiveLaw (torchadp.optim) or None, got "
                                 f"{type(law).__name__}")
            if law is not None and law.estimate is not param:
                raise ValueError(f"{name} must be a law on the controller's own estimate "
                                 f"({'identifier.C_hat' if param is ident.C_hat else 'critic.W_hat'})")
        if policy_improvement is not None and not isinstance(policy_improvement,
                                                             PolicyImprovement):
            raise ValueError(f"policy_improvement must be a PolicyImprovement "
                             f"(torchadp.improvement) or None, got "
                             f"{type(policy_improvement).__name__}")
        if policy_improvement is not None and policy_improvement.gate is not None and not \
                isinstance(identifier_law, ParameterEstimationError):
            raise ValueError("a policy_improvement with a gate needs a ParameterEstimationError "
                             "identifier_law (it gates on that law's online error bound); give "
                             "it gate=None to improve without one")
        if critic_gate is not None:
            critic_gate = check.positive_float("critic_gate", critic_gate)
            if not isinstance(identifier_law, ParameterEstimationError):
                raise ValueError("critic_gate needs a ParameterEstimationError identifier_law "
                                 "(it gates on that law's online error bound)")
        if dt > 2 * ident.k:
            warnings.warn(f"dt = {dt} is more than twice the filter constant k = {ident.k}: the "
                          f"filters (4) are then shorter than a sample and smooth nothing",
                          stacklevel=2)
        if checkpoint_every is not None:
            check.positive_float("checkpoint_every", checkpoint_every)
            if checkpoint_path is None:
                raise ValueError("checkpoint_every needs a checkpoint_path")
        for name, value in (("guard", guard), ("excitation_watch", excitation_watch)):
            want = FaultGuard if name == "guard" else ExcitationWatch
            if value is not None and not isinstance(value, want):
                raise ValueError(f"{name} must be a {want.__name__} or None, got {value!r}")
        dtype, device = ident.A.dtype, ident.A.device
        B, n, m = ident.batch_size, ident.n, ident.m
        self.threads, self.tiles = _threads.choose(threads, B), 1
        if not carry_over:
            _warn_on_carry_over(ident, critic, identifier_law, critic_law, policy_improvement)
        if isinstance(x0, torch.Tensor) and (x0.dtype, x0.device) != (dtype, device):
            raise ValueError(f"x0 is {x0.dtype} on {x0.device} but the controller is {dtype} on "
                             f"{device}; move one of them")
        self.x = check.batched("x0", x0, B, (n,), dtype=dtype, device=device)
        self.u = None
        self.controller, self.metadata = controller, dict(metadata or {})
        self.identifier_law, self.critic_law = identifier_law, critic_law
        self.measurement_noise, self.probing = measurement_noise, probing
        self.critic_gate, self.guard, self.watch = critic_gate, guard, excitation_watch
        self.logger = logger or NullLogger()
        self.log_every, self.record_every = log_every, record_every
        self.truth = {k: torch.as_tensor(v) for k, v in (truth or {}).items()}
        self.checkpoint_path = None if checkpoint_path is None else Path(checkpoint_path)
        self.checkpoint_steps = (None if checkpoint_every is None
                                 else max(1, round(checkpoint_every / dt)))
        self.improvement, self.reference = policy_improvement, reference
        self.improve_steps = (None if policy_improvement is None
                              else max(1, round(policy_improvement.every / dt)))
        # compiled chunks end at checkpoints and improvements
        self._periods = [k for k in (self.checkpoint_steps, self.improve_steps) if k]
        self.N = N = max(1, round(self.T / dt))
        ts = torch.arange(N + 1, dtype=torch.float64) * dt
        self.ref = _reference_on(reference, ident.regressor, ts, B, n, dtype, device)
        self.feedforward = _reference_on(reference, ident.regressor, ts + 0.5 * dt, B, n, dtype,
                                         device)
        for name, sig, width in (("measurement_noise", measurement_noise, n),
                                 ("probing", probing, m)):
            if sig is not None:
                out = sig(0.0)
                if not isinstance(out, torch.Tensor) or out.shape != (B, width) or (
                        out.dtype, out.device) != (dtype, device):
                    raise ValueError(
                        f"{name}(t) must give a ({B}, {width}) {dtype} tensor on {device}, got "
                        f"{getattr(out, 'shape', type(out).__name__)} "
                        f"{getattr(out, 'dtype', '')}")
        self.log_runs = [b for b in log_runs if b < B]
        self.prefixes = {b: (f"run{b}/" if B > 1 else "") for b in self.log_runs}
        # the truths' tags do not change: formed once, logged at every logged step (as their
        # own tags here, and under the estimates' tags for the logger's run beside this one)
        self._truth_tags, self._truth_beside = {}, {}
        for b in self.log_runs:
            self._truth_tags.update(_truth_metrics(self.prefixes[b], self.truth))
            self._truth_beside.update(_truth_metrics(self.prefixes[b], self.truth,
                                                     ("C_hat", "W_hat")))
        K = N // record_every + 1
        p, l = ident.p, critic.l
        new = self.x.new_empty
        self.rec = Trajectory(
            t=ts[::record_every][:K].to(dtype=dtype, device=device),
            x=new(K, B, n), xd=new(K, B, n), u=new(K, B, m),
            C_hat=new(K, B, p, n), W_hat=new(K, B, l),
            excitation_identifier=new(K, B), excitation_critic=new(K, B))
        self.step = -1  # the last sample taken
        self.wall_s = 0.0
        self.masked = {}  # run -> (step, time, signal)
        self.alive = torch.ones(B, dtype=torch.bool, device=device)
        self._all_alive = True
        self.low_since = {"P1": [None] * B, "P2": [None] * B}
        self.reported = {"P1": [False] * B, "P2": [False] * B}
        self.excitation_peak = {"P1": self.x.new_zeros(B), "P2": self.x.new_zeros(B)}
        self.error_scale = self.x.new_zeros(B)  # the largest recorded |e| of each run
        # tensors the step changes in place (views of the module's own), and the
        # buffers that keep their last good values
        self._inplace = {"C_hat": ident.C_hat.detach(), "W_hat": critic.W_hat.detach(),
                         **{f"identifier.{k}": getattr(ident, k) for k in ident.STATE}}
        self._good_copies = {k: v.clone() for k, v in self._inplace.items()}
        self._good, self._good_step = None, -1
        self._started, self._learning = None, None
        bounds = []
        for name, width in zip(_SIGNALS, (n, n, m, p * n, l)):
            bound = guard.weight_bound if guard and name in ("C_hat", "W_hat") else (
                guard.state_bound if guard else math.inf)
            bounds += [bound] * width
        self._bounds = torch.tensor(bounds, dtype=dtype, device=device)
        self._step = OnlineStep(plant, controller, identifier_law, critic_law, dt, critic_gate,
                                bounds=self._bounds if guard is not None else None)
        self._compile = compile
        # the compiled chunk, and the one for chunks that end early (compiled when first needed)
        self._chunk_steps = self._chunk = self._part_chunk = self._chunk_step = None
        self._logging = bool(self.log_runs) and not isinstance(self.logger, NullLogger)
        if _wants_compile(compile, N, ident.p, critic.l, ident.m,
                          getattr(critic_law, "off_trajectory", None)):
            # the samples the loop books are multiples of this: the chunk records only those
            booked = math.gcd(record_every, log_every if self._logging else 0)
            self._chunk_steps = _chunk_steps(chunk_steps, B, ident, critic, record_every,
                                             math.gcd(*self._periods) if self._periods
                                             else None, N, booked)
            self._chunk_step = OnlineStep(plant, controller, identifier_law, critic_law, dt,
                                          critic_gate, bounds=self._step.bounds, unrolled=True)
            if device.type == "cpu":
                self.tiles = _threads.tiles(threads, B)
                if threads is not None:  # the tiles' threads, not OpenMP's inside the kernels
                    self.threads = 1
            self._chunk = CompiledChunk(self._chunk_step, device, tiles=self.tiles,
                                        stride=math.gcd(self._chunk_steps, booked))
        if not isinstance(progress, bool):
            raise ValueError(f"progress must be True or False, got {progress!r}")
        self.progress, self._bar = progress, None

    @property
    def plant(self) -> Callable:
        """The true dynamics the loop integrates (may be swapped between runs)."""
        return self._step.plant

    @plant.setter
    def plant(self, dynamics: Callable):
        for step in (self._step, self._chunk_step):
            if step is not None:
                step.plant = dynamics

    # -- one sample ----------------------------------------------------------
    def _first_sample(self):
        """Sample 0: the filters start, the laws take their first samples."""
        ident, dt = self.controller.identifier, self.dt
        noise, probe, ref, ff = self._inputs(0)
        xm = self.x if noise is None else self.x + noise
        ident.start(xm)
        if self.identifier_law is not None:  # no control held before the first sample
            self.identifier_law.step(*self.identifier_law.identifier_sample(
                ident, ident.filters(), xm.new_zeros(xm.shape[0], ident.m)), dt)
        cs = self.controller(xm, ref[0], ref[1], f_x=ident.f_x, f_xd=ref[2], feedforward=ff,
                             hold=dt)
        if self.critic_law is not None:
            self.critic_law.step(cs.xi, cs.target, dt)
            if self.critic_gate is not None:
                self._learning = self.identifier_law.error_bound_below(self.critic_gate)
                self.critic_law.restart(~self._learning)
        self.u = cs.u if probe is None else cs.u + probe
        return xm

    def _inputs(self, i):
        t = i * self.dt
        noise = None if self.measurement_noise is None else self.measurement_noise(t)
        # the probing is held over the coming interval: its value at the middle, as the
        # feed-forward's, follows the continuous signal to O(dt^2)
        probe = None if self.probing is None else self.probing(t + 0.5 * self.dt)
        return (noise, probe, tuple(r[i] for r in self.ref),
                tuple(r[i] for r in self.feedforward))

    def _chunk_inputs(self, first, count):
        """The inputs of samples ``first .. first + count - 1``, padded to a whole chunk."""
        K = self._chunk_steps
        steps = torch.arange(first, first + K).clamp(max=self.N)
        idx = steps.to(self.x.device)
        # a reference shared by all runs stays (K, 1, .): the graph broadcasts it
        inputs = {"ref": tuple(_rows(r, idx) for r in self.ref),
                  "feedforward": tuple(_rows(r, idx) for r in self.feedforward),
                  "active": torch.arange(K, device=self.x.device) < count}
        ts = steps.to(torch.float64) * self.dt
        for name, source, width, offset in (
                ("noise", self.measurement_noise, self.controller.identifier.n, 0.0),
                ("probe", self.probing, self.controller.identifier.m, 0.5 * self.dt)):
            if source is None:  # none: the step adds nothing
                continue
            if hasattr(source, "on_grid"):
                inputs[name] = source.on_grid(ts + offset)
            else:
                inputs[name] = torch.stack([source(float(t) + offset) for t in ts.tolist()])
        return inputs

    # -- the online state ------------------------------------------------------
    def _live(self) -> dict:
        """References to every tensor that changes from step to step."""
        live = {"x": self.x, "u": self.u, **self._inplace}
        for name, law in (("identifier_law", self.identifier_law),
                          ("critic_law", self.critic_law)):
            if law is not None:
                live.update({f"{name}.{k}": v for k, v in law.state[law.estimate].items()
                             if isinstance(v, torch.Tensor) and k not in EIGENVALUE_KEYS})
        return live

    def _keep_good(self):
        """Remember the state as the last good one.

        ``x``, ``u`` and the law states are replaced, not changed in place, at
        each step, so references keep them; the estimates and the identifier's
        filters change in place and are copied, in one batched copy.
        """
        torch._foreach_copy_(list(self._good_copies.values()), list(self._inplace.values()))
        good = self._live()
        good.update(self._good_copies)
        self._good, self._good_step = good, self.step

    def _put(self, values: dict, rows=None):
        """Write ``values`` back into the online state (only ``rows`` if given)."""
        current = self._live()
        targets, sources = [], []
        for key, value in values.items():
            if rows is not None:
                value = torch.where(rows.view(-1, *([1] * (value.ndim - 1))), value,
                                    current[key])
            if key in ("x", "u"):
                setattr(self, key, value)
            elif key in self._inplace:
                targets.append(self._inplace[key])
                sources.append(value)
            else:
                name, k = key.split(".", 1)
                law = getattr(self, name)
                law.state[law.estimate][k] = value
                for cached in EIGENVALUE_KEYS:
                    law.state[law.estimate].pop(cached, None)
        if targets:
            torch._foreach_copy_(targets, sources)

    def state_dict(self) -> dict:
        """Everything needed to continue this run exactly (see the class docstring)."""
        noise = self.measurement_noise
        return {
            "metadata": self.metadata,
            "step": self.step, "x": self.x, "u": self.u,
            "wall_s": self._wall(),
            "controller": self.controller.state_dict(),
            "identifier_law": None if self.identifier_law is None
            else self.identifier_law.state_dict(),
            "critic_law": None if self.critic_law is None else self.critic_law.state_dict(),
            "noise": noise.state_dict() if hasattr(noise, "state_dict") else None,
            "trajectory": {k: v for k, v in vars(self.rec).items()
                           if isinstance(v, torch.Tensor)},
            "masked": dict(self.masked), "alive": self.alive,
            "low_since": self.low_since, "reported": self.reported,
            "excitation_peak": self.excitation_peak, "error_scale": self.error_scale,
            "improvement": None if self.improvement is None else self.improvement.state_dict(),
        }

    def load_state_dict(self, state: dict) -> None:
        """Continue from :meth:`state_dict` of a loop built with the same arguments."""
        if state["trajectory"]["x"].shape != self.rec.x.shape:
            raise ValueError(f"checkpoint holds a run of shape {tuple(state['trajectory']['x'].shape)}"
                             f" but this loop records {tuple(self.rec.x.shape)}: build the loop "
                             f"with the checkpoint's settings")
        self.step, self.wall_s = state["step"], state["wall_s"]
        self.x, self.u = state["x"], state["u"]
        self.controller.load_state_dict(state["controller"])
        for name in ("identifier_law", "critic_law"):
            if getattr(self, name) is not None:
                getattr(self, name).load_state_dict(state[name])
        if state["noise"] is not None:
            self.measurement_noise.load_state_dict(state["noise"])
        for key, value in state["trajectory"].items():
            getattr(self.rec, key).copy_(value)
        self.masked, self.alive = dict(state["masked"]), state["alive"]
        self._all_alive = bool(self.alive.all())
        self.low_since, self.reported = state["low_since"], state["reported"]
        self.excitation_peak = dict(state["excitation_peak"])
        # (checkpoints from before the policy improvement hold neither)
        self.error_scale = state.get("error_scale", self.error_scale)
        if self.improvement is not None and state.get("improvement") is not None:
            self.improvement.load_state_dict(state["improvement"])
        self._keep_good()

    def _wall(self) -> float:
        return self.wall_s + (time.perf_counter() - self._started if self._started else 0)

    def save_checkpoint(self, path=None) -> Path:
        """Write :meth:`state_dict` atomically to ``path`` (default: ``checkpoint_path``)."""
        path = path or self.checkpoint_path
        if path is None:
            raise ValueError("save_checkpoint needs a path (or a checkpoint_path for the loop)")
        return save_atomic(self.state_dict(), path)

    # -- bookkeeping -----------------------------------------------------------
    def _book(self, steps, x, u, C_hat, W_hat, ranges, learning):
        """Record, watch and log the samples ``steps`` (a list, ascending).

        ``x``, ``u``, ``C_hat``, ``W_hat`` hold those samples along a leading
        dimension; ``ranges[name]`` is ``(lambda_min, lambda_max)`` of ``P1`` or
        ``P2`` there (each ``(R, B)``, or None without that law); ``learning``
        the gate's mask ``(R, B)`` or None.
        """
        rec, every = self.rec, self.record_every
        zero = x.new_zeros(x.shape[:2])
        lam = {name: zero if r is None else r[0] for name, r in ranges.items()}
        rows = [r for r, i in enumerate(steps) if i % every == 0]
        if rows:
            ks = [steps[r] // every for r in rows]
            idx = torch.tensor(rows, device=x.device)
            ref_idx = torch.tensor([steps[r] for r in rows], device=x.device)
            rec.x[ks], rec.xd[ks], rec.u[ks] = x[idx], self.ref[0][ref_idx], u[idx]
            rec.C_hat[ks], rec.W_hat[ks] = C_hat[idx], W_hat[idx]
            rec.excitation_identifier[ks] = lam["P1"][idx]
            rec.excitation_critic[ks] = lam["P2"][idx]
            if self.improvement is not None:  # only the improvement reads it
                e = x[idx] - self.ref[0][ref_idx]
                self.error_scale = torch.maximum(self.error_scale, e.norm(dim=-1).amax(0))
            if self.watch is not None:
                self._watch_excitation([steps[r] for r in rows], {
                    name: None if r is None else (r[0][idx], r[1][idx])
                    for name, r in ranges.items()}, None if learning is None else learning[idx])
        if not self._logging:
            return
        for r, i in enumerate(steps):
            if i % self.log_every:
                continue
            metrics = dict(self._truth_tags)
            for b in self.log_runs:
                metrics.update(_metrics(b, self.prefixes[b], x[r], self.ref[0][i], u[r],
                                        C_hat[r], W_hat[r], lam["P1"][r], lam["P2"][r]))
            metrics["time_s"] = i * self.dt  # the step axis in seconds
            self.logger.log_metrics(metrics, step=i)
            if self._truth_beside:  # drawn in its own colour in the estimates' charts
                self.logger.beside("truth").log_metrics(self._truth_beside, step=i)

    def _book_current(self, i):
        """:meth:`_book` of the current sample ``i`` (the eager loop)."""
        if i % self.record_every and (not self._logging or i % self.log_every):
            return
        ident, critic = self.controller.identifier, self.controller.critic
        ranges = {name: None if law is None or law.eigenvalue_range() is None
                  else tuple(v[None] for v in law.eigenvalue_range())
                  for name, law in (("P1", self.identifier_law), ("P2", self.critic_law))}
        self._book([i], self.x[None], self.u[None], ident.C_hat[None], critic.W_hat[None],
                   ranges, None if self._learning is None else self._learning[None])

    def _watch_excitation(self, steps, ranges, learning):
        """The excitation watch over the recorded samples ``steps``."""
        for name, law_range in ranges.items():
            if law_range is None:
                continue
            lam, top = law_range  # (R, B)
            since, reported = self.low_since[name], self.reported[name]
            if self.watch.relative:
                peak = torch.cummax(torch.cat([self.excitation_peak[name][None], top]), 0)[0]
                self.excitation_peak[name] = peak[-1]
                peak = peak[1:]
                lam = torch.where(peak > 0, lam / peak.clamp(min=torch.finfo(peak.dtype).tiny),
                                  torch.zeros_like(lam))
            low = lam < self.watch.threshold
            if name == "P2" and learning is not None:
                low = low & learning  # a gated critic is not learning at all
            if not any(v is not None for v in since) and not bool(low.any()):
                continue  # the common case: nothing low, nothing pending
            for i, row in zip(steps, low.tolist()):
                t, newly = i * self.dt, []
                for b, is_low in enumerate(row):
                    if not is_low:
                        since[b], reported[b] = None, False
                        continue
                    since[b] = t if since[b] is None else since[b]
                    if not reported[b] and t - since[b] >= self.watch.window:
                        reported[b] = True
                        newly.append(b)
                if newly:
                    self._report_excitation(name, i, newly)

    def _report_excitation(self, name, i, newly):
        who, what = (("identifier", "C_hat") if name == "P1" else ("critic", "W_hat"))
        measure = (f"lambda_min({name}) / (its largest lambda_max so far)"
                   if self.watch.relative else f"lambda_min({name})")
        runs = (str(newly) if len(newly) <= 8
                else f"{newly[:8]}".rstrip("]") + f", ...] ({len(newly)} runs)")
        text = (f"loss of excitation: {measure} of the {who} below "
                f"{self.watch.threshold:g} for {self.watch.window:g} s or more at "
                f"t = {i * self.dt:.3f} s, runs {runs}. The law no longer corrects {what} along "
                f"its least excited direction: if {what} had converged it stays there "
                f"and this can be ignored; if not, add excitation (probing, a richer "
                f"reference)")
        warnings.warn(text, ExcitationWarning, stacklevel=6)
        self.logger.log_event(f"events/loss_of_excitation_{name}", text, step=i)

    def _faults(self, i, xm, bad) -> dict:
        """Fault checks on the sample just taken: ``{run: (signal, description)}``.

        ``bad`` is the step's own flag per run (or None): where no run is bad
        and none is masked, nothing more is computed.
        """
        if bad is not None and self._all_alive and not bool(bad.any()):
            return {}
        ident, critic = self.controller.identifier, self.controller.critic
        B = self.x.shape[0]
        parts = [self.x, xm, self.u, ident.C_hat, critic.W_hat]  # in _SIGNALS order
        z = torch.cat([s.reshape(B, -1) for s in parts], dim=1)
        within = z.abs() <= self._bounds  # NaN compares False: counted as bad
        if self._all_alive and bool(within.all()):
            return {}
        bad_entries = ~within
        bad = bad_entries.any(dim=1) & self.alive
        if not bool(bad.any()):
            return {}
        edges = torch.tensor([s[0].numel() for s in parts]).cumsum(0).tolist()
        t = i * self.dt
        faults = {}
        for b in torch.nonzero(bad).flatten().tolist():
            col = bad_entries[b].nonzero().flatten()[0].item()
            signal = next(name for name, edge in zip(_SIGNALS, edges) if col < edge)
            value = z[b, col].item()
            kind = "non-finite" if not math.isfinite(value) else "out-of-bound"
            faults[b] = (signal, f"{kind} {signal} ({value:.6g}) at t = {t:.6g} s, step {i}, "
                                 f"run {b}")
        return faults

    def _mask(self, i, faults):
        rows = torch.zeros_like(self.alive)
        rows[list(faults)] = True
        self._put(self._good, rows=rows)
        self.alive = self.alive & ~rows
        self._all_alive = False
        for b, (signal, text) in faults.items():
            self.masked[b] = (i, round(i * self.dt, 9), signal)
            warnings.warn(f"masked: {text}", RuntimeWarning, stacklevel=4)
            self.logger.log_event("events/masked_run", f"masked: {text}", step=i)

    def _stop(self, i, faults):
        """Put back the last good state, checkpoint it, flush the logger, raise."""
        run, (signal, text) = next(iter(faults.items()))
        path = None
        if self._good is not None:
            self._put(self._good)
            self.step = self._good_step
            if self.checkpoint_path is not None:
                path = self.save_checkpoint()
        self.logger.flush()
        where = f"; the last good state (step {self.step}) is in {path}" if path else ""
        recorded = self.rec.trimmed(self.step // self.record_every + 1 if self.step >= 0 else 0)
        recorded.steps, recorded.wall_s = self.step, self._wall()
        recorded.extra["masked"] = dict(self.masked)
        raise Divergence(f"run stopped: {text}{where}", i, i * self.dt, run, signal, path,
                         recorded)

    # -- the loop --------------------------------------------------------------
    def run(self) -> Trajectory:
        """Run from where the loop is to ``T``; returns the recorded :class:`Trajectory`."""
        if self.step < 0:
            for b in self.log_runs:
                ident = self.controller.identifier
                self.logger.group(_charts(self.prefixes[b], ident.p, ident.n,
                                          self.controller.critic.l, self.truth))
        with _threads.intra_op(self.threads), self._progress_bar():
            return self._run()

    @contextlib.contextmanager
    def _progress_bar(self):
        if not self.progress:
            yield
            return
        from tqdm import tqdm

        with tqdm(total=self.N, initial=max(self.step, 0), unit="step", delay=2.0, leave=False,
                  desc="torchadp", mininterval=0.5) as self._bar:
            try:
                yield
            finally:
                self._bar = None

    def _run(self) -> Trajectory:
        start = self._started = time.perf_counter()
        try:
            # eager: inference_mode has less per-operation overhead than no_grad;
            # compiled graphs measured slower under it at large batches
            with torch.no_grad() if self._chunk is not None else torch.inference_mode():
                if self.step < 0:
                    self._after_step(0, self._first_sample(), None)
                i = self.step + 1
                while i <= self.N:
                    last = self._chunk_end(i)
                    if last is None or not self._run_chunk(i, last):
                        # eager, or replaying a chunk with a fault: the guard finds its step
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
            self.wall_s += time.perf_counter() - start
            self._started = None
            self._leave_inference()
        self.rec.steps, self.rec.wall_s = self.N, self.wall_s
        self.rec.extra.update(masked=dict(self.masked), chunk_threads=self.tiles)
        if self.improvement is not None:
            self.rec.extra["improvements"] = self.improvement.history
        return self.rec

    def _eager_step(self, i):
        noise, probe, ref, feedforward = self._inputs(i)
        new, out = self._step(self._live(), ref, feedforward, noise, probe)
        self._put(new)
        self._learning = out["learning"]
        self._after_step(i, out["xm"], out["bad"])

    def _chunk_end(self, i):
        """The last sample of the compiled chunk that starts at ``i``; None: go eager."""
        if self._chunk is None or not self._all_alive:
            return None
        K = self._chunk_steps
        last = min(self.N, (i - 1) // K * K + K)  # chunks aligned to the run, so resuming
        for period in self._periods:              # mid-chunk gives the same arithmetic
            last = min(last, -(-i // period) * period)
        return last

    def _run_chunk(self, first, last) -> bool:
        """Samples ``first .. last`` in one compiled graph; False (nothing changed) on a fault."""
        count = last - first + 1
        state = self._live()  # packed into one new tensor: no graph input aliases the modules'
        inputs = self._chunk_inputs(first, count)
        if count == self._chunk_steps:
            del inputs["active"]
            chunk = self._chunk
        else:
            if self._part_chunk is None:
                self._part_chunk = CompiledChunk(self._chunk_step, self.x.device, masked=True,
                                                 tiles=self.tiles)
            chunk = self._part_chunk
        try:
            new, ys = chunk(state, inputs)
        except Exception as err:  # noqa: BLE001  (anything torch.compile may raise)
            if self._compile != "auto":
                raise
            warnings.warn(f"compile='auto': the loop could not be compiled ({type(err).__name__}: "
                          f"{str(err).splitlines()[0][:200]}); running eagerly", RuntimeWarning,
                          stacklevel=5)
            self._chunk = None
            return False
        if "bad" in ys and bool(ys["bad"].any()):  # any fault up to each recorded sample
            return False
        self._put(new)
        steps = [i for i in range(first, last + 1) if i % self.record_every == 0
                 or (self._logging and i % self.log_every == 0)]
        stride = chunk.stride  # record r is of sample first + (r + 1) stride - 1
        if "learning" in ys:
            self._learning = ys["learning"][count // stride - 1]
        if steps:
            idx = torch.tensor([(i - first + 1) // stride - 1 for i in steps],
                               device=self.x.device)
            ranges = {name: eigenvalue_range(ys[name][idx]) if name in ys else None
                      for name in ("P1", "P2")}
            self._book(steps, ys["x"][idx], ys["u"][idx], ys["C_hat"][idx], ys["W_hat"][idx],
                       ranges, ys["learning"][idx] if "learning" in ys else None)
        self._done_through(last)
        return True

    def _leave_inference(self):
        """Swap the tensors made under ``inference_mode`` for ordinary ones.

        The loop runs in inference mode (cheaper per operation than
        ``no_grad``); what it leaves behind must stay usable by ordinary code,
        in-place operations and autograd included.
        """
        for key, value in self._live().items():
            if isinstance(value, torch.Tensor) and torch.is_inference(value):
                self._put({key: value.clone()})
        self.excitation_peak = {k: v.clone() for k, v in self.excitation_peak.items()}
        self._keep_good()

    def _after_step(self, i, xm, bad):
        if self.guard is not None:
            if not self._all_alive:
                self._put(self._good, rows=~self.alive)  # masked runs stay frozen
            faults = self._faults(i, xm, bad)
            if faults:
                if self.guard.on_fault == "raise" or self._good is None:
                    self._stop(i, faults)
                self._mask(i, faults)
                if not self.alive.any():
                    self._stop(i, faults)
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
            if not self._logging or len(improvement.history) == calls:
                return
            last = improvement.history[-1]
            metrics = {}
            for b in self.log_runs:
                J = last["J_new"][b] if last["taken"][b] else last["J_old"][b]
                if last["ready"][b] and math.isfinite(J):
                    metrics[f"{self.prefixes[b]}critic/J_hat"] = J
                metrics[f"{self.prefixes[b]}critic/improved"] = float(taken[b])
            self.logger.log_metrics(metrics, step=i)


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
