"""One sample of the online loop as a pure function, and many of them in one compiled graph.

The online state is a flat ``dict`` of tensors: the plant state ``x``, the
held control ``u``, the identifier's filters (``identifier.<name>`` for each
name of ``Identifier.STATE``), the estimates ``C_hat``, ``W_hat`` and each
law's state (``identifier_law.<name>`` for each name of the law's ``STATE``:
``identifier_law.PQ``, ``identifier_law.sample`` for the PEE law). :class:`OnlineStep`
maps it, with the inputs of one sample (reference, feed-forward, noise,
probing), to the state one sample later; the modules (identifier, critic,
controller, laws) supply the pure functions and the constants, so the eager
loop and the compiled chunk run the same code.

:class:`CompiledChunk` runs ``K`` samples inside one graph
(torch's ``scan``, :func:`torchadp.compile.internals.scan`; inductor's C++
wrapper turns it into a C++ loop), returning the state after them and, for every sample, what the loop
records and the fault flags; the state, inputs and records cross the graph's
boundary packed into one flat tensor each (:class:`Packing`). ``scan`` is a
prototype feature of torch: the eager step stays the reference, and the tests
hold the two together.
"""

from __future__ import annotations

import functools
import math
import types

import torch

from ..compile import internals, small
from ..compile import packages as aot
from ..compile.inductor import OPTION, with_stack_allocation
from ..optim.base import regression_sample
from ..utils import threads as _threads


def rk4_step(dynamics, x, u, dt):
    """One classical Runge-Kutta step of ``x' = dynamics(x, u)`` with ``u`` held."""
    k1 = dynamics(x, u)
    k2 = dynamics(torch.add(x, k1, alpha=0.5 * dt), u)
    k3 = dynamics(torch.add(x, k2, alpha=0.5 * dt), u)
    k4 = dynamics(torch.add(x, k3, alpha=dt), u)
    return (torch.add(x, k1, alpha=dt / 6).add_(k2, alpha=dt / 3).add_(k3, alpha=dt / 3)
            .add_(k4, alpha=dt / 6))


def out_of_bounds(signals, bounds):
    """``(B,)``: whether any entry of the ``(B, ...)`` signals is non-finite or above its bound.

    ``bounds`` holds one bound per entry of the signals flattened per run and
    put side by side.
    """
    B = signals[0].shape[0]
    z = torch.cat([s.reshape(B, -1) for s in signals], dim=1)
    return ~(z.abs() <= bounds).all(dim=1)  # NaN compares False: counted as bad


class OnlineStep:
    """The sample ``i - 1 -> i`` of the online loop, a pure function of the online state.

    The plant moves over the hold interval (RK4, control held); the (noisy)
    measurement updates the identifier's filters (4); the identifier law (7)
    moves ``C_hat``; the critic law (38) takes the HJB sample (33) of the
    control (29) with the new ``C_hat`` and, by a predictor and a corrector
    step, the new ``W_hat``; the control is held at its value at the middle of
    the interval (:meth:`~torchadp.TrackingController.with_weights`). The
    critic is gated (when ``critic_gate`` is set) by the identifier's online error bound
    (Remark 3), with ``P2``, ``Q2`` held at zero while the gate is closed.

    Parameters
    ----------
    plant, controller, identifier_law, critic_law, dt, critic_gate
        As for :class:`~torchadp.OnlineLoop`.
    bounds : Tensor or None
        Entry bounds of ``[x, measurement, u, C_hat, W_hat]`` flattened per
        run; None: no fault flags.
    diagnose : bool
        A compiled chunk records :meth:`diagnostics` too (for the logger).
    unrolled : bool
        Small solves and the gate's definiteness test written out elementwise
        (for a compiled graph) instead of ``torch.linalg`` calls.
    graph : bool
        The step runs inside a graph (implied by ``unrolled``). Without it the
        step may branch on a tensor's value: with the gate closed in every run,
        the critic law is told not to move ``W_hat`` at all (``update=False``),
        which skips its step. A graph of large laws (``graph`` without
        ``unrolled``) takes ``torch.linalg``'s solves and the Krylov step.
    """

    def __init__(self, plant, controller, identifier_law, critic_law, dt, critic_gate=None,
                 bounds=None, unrolled=False, diagnose=False, graph=False):
        self.plant, self.controller, self.diagnose = plant, controller, diagnose
        self.identifier_law, self.critic_law = identifier_law, critic_law
        self.dt, self.critic_gate, self.bounds, self.unrolled = dt, critic_gate, bounds, unrolled
        self.graph = graph or unrolled
        self._identify = (None if identifier_law is None
                          else identifier_law.interval_function(dt, unrolled))
        # a small critic's solves written out inside a graph of a large identifier's: a
        # torch.linalg call there goes through the proxy executor (a compiled call at
        # p = 128 with the recursive identifier step: 147 us with the critic's two, 125 without)
        critic_unrolled = unrolled or (self.graph and critic_law is not None and max(
            critic_law.estimate.shape[1], controller.identifier.m) <= COMPILE_MAX_FEATURES)
        self._predict, self._correct = ((None, None) if critic_law is None
                                        else critic_law.predictor_corrector(dt, critic_unrolled))

    def __call__(self, state: dict, ref, feedforward, noise=None, probe=None):
        """``(state, out)`` one sample later: the plant moves, then the controller samples it.

        ``ref`` and ``feedforward`` are ``(xd, xd', f(xd))`` at the new sample
        and at the middle of the coming hold interval; ``noise (B, n)`` and
        ``probe (B, m)`` may be None. ``out`` holds the measurement ``xm``, the
        gate's ``learning`` mask (or None) and the fault flags ``bad`` (or None).
        """
        x = rk4_step(self.plant, state["x"], state["u"], self.dt)
        xm = x if noise is None else x + noise
        new, out = self.sample(state, xm, ref, feedforward, probe)
        new["x"] = x
        out["bad"] = None if self.bounds is None else out_of_bounds(
            (x, xm, new["u"], new["C_hat"], new["W_hat"]), self.bounds)
        return new, out

    def sample(self, state: dict, xm, ref, feedforward, probe=None):
        """``(state, out)``: the controller's part of the sample, at the measurement ``xm``.

        What a sampled-data controller does at each sample (:class:`~torchadp.SampledController`):
        the filters, the identifier law, the critic law and the control to hold.
        ``state`` needs no plant state ``x``; ``out`` holds ``xm`` and ``learning``.
        """
        ctrl, dt = self.controller, self.dt
        ident = ctrl.identifier
        new = dict(state)
        filters = ident.filter_step(tuple(state[f"identifier.{k}"] for k in ident.STATE), xm,
                                    state["u"], dt)
        new.update({f"identifier.{k}": v for k, v in zip(ident.STATE, filters)})
        C_hat = state["C_hat"]
        if self.identifier_law is not None:
            law = self.identifier_law
            phi, y = law.identifier_sample(ident, filters, state["u"])
            law_state, C_hat = self._identify(
                self.law_state(state, "identifier_law"), regression_sample(phi, y), C_hat)
            new.update({f"identifier_law.{k}": v for k, v in law_state.items()})
        W_hat = state["W_hat"]
        # with a critic law the corrector recomputes the held control: not needed here then
        cs = ctrl(xm, *ref[:2], f_x=filters[1], f_xd=ref[2], feedforward=feedforward,
                  C_hat=C_hat, W_hat=W_hat, hold=dt if self.critic_law is None else None,
                  hjb=self.critic_law is not None)
        learning = None
        if self.critic_law is not None:
            update = True
            if self.critic_gate is not None:
                p = ident.p
                PQ1 = new["identifier_law.PQ"]
                learning = update = self.identifier_law.error_bound_below_of(
                    self.critic_gate, PQ1[..., :p], PQ1[..., p:], C_hat, unrolled=self.unrolled)
                if not self.graph and not bool(learning.any()):
                    update = False  # eagerly, with no run learning, the law skips moving W
            law_state = self.law_state(state, "critic_law")
            off, extra = getattr(self.critic_law, "off_trajectory", None), {}
            if off is not None:  # HJB samples off the trajectory, at the new reference
                scale = torch.maximum(law_state["scale"], cs.e.norm(dim=-1))
                points = off.points(law_state["draws"], scale, ident.n)
                extra["extra"] = off.samples(ctrl, points, ref[0], ref[2], C_hat, W_hat)
            # Xi, Theta depend on W_hat through ue: a sample taken with the previous weights
            # lags the law by a step, an O(dt Gamma2) error. Predict W at t_i, then take the
            # sample at t_i with it and step again (the corrector).
            W_next, prediction = self._predict(
                law_state, regression_sample(cs.xi, cs.target.unsqueeze(-1)), W_hat, update,
                **extra)
            cs = ctrl.with_weights(cs, W_next, hold=dt)
            if off is not None:
                extra["extra"] = off.samples(ctrl, points, ref[0], ref[2], C_hat, W_next)
            law_state, W_hat = self._correct(
                law_state, regression_sample(cs.xi, cs.target.unsqueeze(-1)), W_hat, update,
                prediction, **extra)
            if off is not None:
                law_state = {**law_state, "scale": scale, "draws": law_state["draws"] + 1}
            if learning is not None:  # data seen through a wrong model must not stay in the law
                law_state = self.critic_law.restart_state(law_state, ~learning)
            new.update({f"critic_law.{k}": v for k, v in law_state.items()})
        u = cs.u if probe is None else cs.u + probe
        new.update(u=u, C_hat=C_hat, W_hat=W_hat)
        return new, {"xm": xm, "learning": learning}

    def law_state(self, state: dict, name: str) -> dict:
        """The state of the law ``name`` (``'identifier_law'``, ``'critic_law'``) in ``state``."""
        return {k: state[f"{name}.{k}"] for k in getattr(self, name).STATE}

    def diagnostics(self, state: dict) -> dict:
        """What tells without a truth whether learning converges, ``(B,)`` each, for the laws there are.

        ``identifier_M``: ``||P1 C_hat - Q1||_F`` (a parameter-estimation-error
        identifier law; over ``lambda_min(P1)`` it is the error bound of Remark 3).
        ``identifier_residual``, ``critic_residual``: the relative residual of
        each law's latest sample ``[phi; y]``, ``|y - theta^T phi| / (|y| +
        |phi| |theta|)``, between 0 (the estimate explains the sample) and 1:
        of the filtered regression (11) for the identifier, of the HJB
        relation (33) for the critic.
        """
        out = {}
        for key, name, estimate in (("identifier", "identifier_law", "C_hat"),
                                    ("critic", "critic_law", "W_hat")):
            law = getattr(self, name)
            if law is None:
                continue
            theta = state[estimate]
            theta = theta.unsqueeze(-1) if theta.ndim == 2 else theta  # (B, p, q)
            p, q = theta.shape[1:]
            if f"{name}.sample" not in state or law.target_width() != q:
                continue  # before a sample; or a law whose sample is not [phi; y] (an observer)
            sample = state[f"{name}.sample"]
            phi, y = sample[:, :p], sample[:, p:]
            r = y - small.matmul(phi.unsqueeze(1), theta).squeeze(1)
            scale = y.norm(dim=1) + phi.norm(dim=1) * theta.flatten(1).norm(dim=1)
            out[f"{key}_residual"] = r.norm(dim=1) / scale.clamp(min=torch.finfo(y.dtype).tiny)
            if key == "identifier" and f"{name}.PQ" in state and hasattr(law, "error_bound"):
                PQ = state[f"{name}.PQ"]
                out["identifier_M"] = (small.matmul(PQ[..., :p], theta) - PQ[..., p:]).flatten(
                    1).norm(dim=1)
        return out

    def excitation_matrices(self, state: dict) -> dict:
        """``{'P1': ..., 'P2': ...}``: each law's :meth:`~torchadp.optim.AdaptiveLaw.excitation_matrix`.

        A law that is absent or has none is left out.
        """
        out = {}
        for key, name in (("P1", "identifier_law"), ("P2", "critic_law")):
            law = getattr(self, name)
            matrix = None if law is None else law.excitation_matrix(self.law_state(state, name))
            if matrix is not None:
                out[key] = matrix
        return out


#: inductor settings for the chunk: the C++ wrapper makes the scan a C++ loop,
#: and the scan is marked cacheable so inductor's disk cache serves later
#: processes (torch leaves graphs with a scan out of that cache by default; the
#: scan's body is a subgraph of the cached graph, so its key covers the body).
#: Raising the ``realize_*`` thresholds (fewer, larger kernels) gained 5% at one
#: run and cost 1.8x at 256 runs (values recomputed inside the fused kernels).
#: Vectorising runs along a tensor's last dimension, here 1 to 5 numbers (a
#: state's or a matrix's), so SIMD code is mostly masked tails: scalar code
#: ran 1.2 to 1.5 times faster at 1 to 1024 runs (a package of many runs lays the
#: runs last and takes SIMD over them instead: :data:`BATCH_LAST_RUNS`).
INDUCTOR_OPTIONS = {"cpp_wrapper": True, "cpp.vec_isa_ok": False,
                    "unsafe_marked_cacheable_functions": {"torch.ops.higher_order.scan":
                                                          "torchadp-5"}}
#: a compiled step writes its solves out elementwise for p, l, m up to this; above, the
#: loop's chunk and the sampled controller's sample call torch.linalg's (and the Krylov step)
COMPILE_MAX_FEATURES = 16


def solves_written_out(p: int, l: int, m: int) -> bool:
    """Whether a compiled step writes its solves out (:data:`COMPILE_MAX_FEATURES`)."""
    return max(p, l, m) <= COMPILE_MAX_FEATURES


#: the same for a chunk packaged ahead of time (:mod:`torchadp.aot`, always C++)
AOT_OPTIONS = {"cpp.vec_isa_ok": False}
#: for a chunk of large laws (``OnlineStep(graph=True, unrolled=False)``) the rows are long
#: (a critic of 528 weights): SIMD C++ ran its 32-state sample 2.9 times as fast as scalar
LARGE = {"cpp.vec_isa_ok": True}
#: a packaged chunk of small laws whose tile has at least this many runs is built with
#: the runs last in every buffer (:func:`torchadp.compile.inductor.batch_last`, the joins' too) and
#: in SIMD C++ over them. The paper's chunk, one thread, a process's second run of 4 s,
#: against the runs-first scalar build: 2.0 times the time at 4 runs, 0.96 at 16, 0.91 at 32,
#: 0.79 at 64, 0.63 at 256; at 1024 runs in two tiles of 512, 0.48 and 0.53
BATCH_LAST_RUNS = 16


#: a graph lays a carried tensor of at least this many numbers a run out in its own shape
#: before it joins the flat state (:func:`_laid_out`)
LAID_OUT_MIN = 4096


def _laid_out(t: torch.Tensor, lead: int) -> torch.Tensor:
    """``t``, inside a graph being built held in a buffer of its own shape where it is large.

    Flattened into the join unbuffered, the producer of a large matrix (the
    critic's ``[P | Q]``, 528 x 529 a run at n = 32) runs as one loop over its
    numbers that finds its rows and columns by division, in scalar C++; in its
    own shape its loops are rows and columns, in SIMD, and the join copies it.
    """
    if not small.compiling() or t.dim() - lead < 2 or math.prod(t.shape[lead:]) < LAID_OUT_MIN:
        return t
    strides = [1]
    for size in reversed(t.shape[1:]):
        strides.insert(0, strides[0] * size)
    return internals.force_stride_order(t, strides)


class Packing:
    """Where each tensor of a dict lies in one flat ``(..., width, B)`` tensor.

    A compiled loop body pays for each tensor it takes in and hands on (a
    tensor handle per sample): the chunk carries the online state, reads the
    inputs and writes the records as one flat tensor each. The batch
    dimension comes last, so a piece is contiguous along it (at 1024 runs the
    chunk's sample took 640 us so, 720 us batch-first; the same at one run).
    ``tensors`` gives each key's
    shape after ``lead`` leading dimensions (the batch dimension the last of
    them); a key's entries take the flat tensor's dtype and come back in their
    own (a mask as 0 and 1).
    """

    def __init__(self, tensors: dict, lead: int):
        self.lead, self.slices, start = lead, {}, 0
        for key, value in tensors.items():
            shape = tuple(value.shape[lead:])
            width = math.prod(shape)
            self.slices[key] = (start, width, shape, value.dtype)
            start += width
        self.width = start

    def pack(self, tensors: dict, dtype: torch.dtype) -> torch.Tensor:
        """``(*lead[:-1], width, B)``: the tensors flattened, one above the other."""
        return torch.cat(self.pieces(tensors, dtype), dim=-2)

    def pieces(self, tensors: dict, dtype: torch.dtype) -> list:
        """What :meth:`pack` joins, each ``(*lead[:-1], rows, B)``: for a join of more (one
        join writes its pieces in place; a join of a join copies the inner one)."""
        return [_laid_out(tensors[k], self.lead).reshape(*tensors[k].shape[:self.lead], -1)
                .movedim(-1, -2).to(dtype) for k in self.slices]

    def unpack(self, flat: torch.Tensor, keys=None) -> dict:
        """The tensors of ``flat (..., width, B)`` (those of ``keys`` only, if given), views
        where the dtype is the flat one's."""
        lead = (*flat.shape[:-2], flat.shape[-1])
        return {k: flat.narrow(-2, start, width).movedim(-2, -1).reshape(*lead, *shape).to(dtype)
                for k, (start, width, shape, dtype) in self.slices.items()
                if keys is None or k in keys}


def _rows_of(tensors: dict, rows: slice, B: int, dim: int = 0) -> dict:
    """``rows`` of the runs along ``dim`` of each tensor (in tuples too) with ``B`` there."""
    def cut(t):
        return t.narrow(dim, rows.start, rows.stop - rows.start) if t.dim() > dim and \
            t.shape[dim] == B else t
    return {k: tuple(cut(t) for t in v) if isinstance(v, tuple) else cut(v)
            for k, v in tensors.items()}


def _flat_inputs(inputs: dict) -> dict:
    """The chunk's inputs as one ``(K, B or 1, width)`` tensor per name."""
    flat = {}
    for name, value in inputs.items():
        if isinstance(value, tuple):
            flat.update({f"{name}.{i}": v for i, v in enumerate(value)})
        else:
            flat[name] = value.reshape(value.shape[0], 1, 1) if value.dim() == 1 else value
    return flat


def _input_groups(inputs: dict) -> dict:
    """:func:`_flat_inputs`, grouped by the width of the batch dimension (all runs' or one)."""
    groups = {}
    for key, value in _flat_inputs(inputs).items():
        groups.setdefault(value.shape[1], {})[key] = value
    return groups


def _body_inputs(flat: dict) -> tuple:
    """``(ref, feedforward, noise, probe, active)`` of one sample from :func:`_flat_inputs`'s form.

    ``noise``, ``probe``, ``active``: None where the chunk has none.
    """
    tables = tuple(tuple(flat[f"{name}.{i}"] for i in range(3)) for name in ("ref", "feedforward"))
    return (*tables, flat.get("noise"), flat.get("probe"), flat.get("active"))


#: the flags a chunk carries beside the online state: the gate's mask at the
#: latest sample, and whether any sample of the chunk so far had a fault
FLAGS = ("learning", "bad")


def _record(step: OnlineStep, state: dict) -> dict:
    """What a chunk records of a sample: the state's signals, the laws' excitation, the flags."""
    record = {k: state[k] for k in ("x", "u", "C_hat", "W_hat")}
    record.update(step.excitation_matrices(state))
    if step.diagnose:  # only where they are logged: at one run they cost 6% of a sample
        record.update(step.diagnostics(state))
    record.update({k: state[k] for k in FLAGS if k in state})
    return record


class CompiledChunk:
    """``chunk(state, inputs) -> (state, records)`` over the leading dimension of ``inputs``.

    ``inputs`` holds ``ref``, ``feedforward`` (tuples of ``(K, B, .)``) and,
    where the loop has them, ``noise (K, B, n)`` and ``probe (K, B, m)``; with
    ``masked=True``, ``active (K,)`` too: False for padding samples past the
    end of the run, which leave the state as it is (a chunk that ends early;
    the unmasked graph, used for whole chunks, saves that selection).
    ``records`` holds, for every ``stride``-th sample (the last of each
    ``stride`` samples; ``K`` a multiple of ``stride``), ``x``, ``u``,
    ``C_hat``, ``W_hat``, ``P1``/``P2`` (for the laws there are), ``learning``
    (gated critic: the gate's mask) and ``bad`` (fault flags: whether any
    sample of the chunk up to that one had a fault).

    The ``K`` samples run inside one graph (torch's ``scan``;
    with ``stride > 1`` a scan over groups of ``stride`` samples, each a scan),
    built at the first call: on CPU into a package stored for later
    processes (:mod:`torchadp.aot`; :attr:`packaged` is its path), else (or
    with packages off, or where the export fails) by ``torch.compile``. With
    ``background``, a package not stored yet is built in a background process
    and the call returns None until it is there (the caller runs those
    samples eagerly). The
    state, the inputs (per width of the batch dimension: shared by all runs
    or not) and the records each travel as one flat tensor
    (:class:`Packing`), and on CPU the body's small temporaries live on the
    C++ stack (:mod:`torchadp.compile.inductor`): at one run that took a sample of
    the paper's example from 35 to 3.5 us (1.7 us packaged). A package of at
    least :data:`BATCH_LAST_RUNS` runs a tile lays every buffer out with the
    runs last and its C++ loops over them innermost, in SIMD (the paper's chunk
    at 1024 runs: about half the time). Writing records
    for only the samples the loop books saves their stores: at 1024 runs a
    record of every sample cost a fifth of the chunk.

    ``tiles > 1`` (a divisor of the batch) runs the batch as that many equal
    slices of the runs, each through the same single-threaded graph in its
    own thread (the graph's C++ runs without the GIL). The runs are independent,
    so the numbers are the same; unlike OpenMP threads inside the kernels,
    which meet at a barrier after each of its ~80 loops, a tile whose thread
    loses its core delays only itself (at 1024 runs on 2 cores, one of them
    kept busy by another process: 2 OpenMP threads took 4x one thread's time,
    2 tiles 0.83 of it).
    """

    def __init__(self, step: OnlineStep, device: torch.device, masked: bool = False,
                 stride: int = 1, tiles: int = 1, background: bool = False):
        for name, value in (("stride", stride), ("tiles", tiles)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        if masked and stride != 1:
            raise ValueError("a masked chunk records every sample (stride=1)")
        self.step, self.masked, self.stride, self.tiles = step, masked, stride, tiles
        self.device, self.background = device, background
        self.options = None  # chosen at the first build: finding them imports inductor
        self.packaged = None  # the package's path, where the chunk runs from one
        self.key_path = None  # where its package lies, once its key is taken (on CPU)
        self._compiled = self._layouts = None

    def __call__(self, state: dict, inputs: dict):
        B = state["x"].shape[0]
        if B % self.tiles:
            raise ValueError(f"{self.tiles} tiles need a batch they divide, got {B} runs")
        size = B // self.tiles
        parts = [self._prepare(state, inputs)] if self.tiles == 1 else [
            self._prepare(_rows_of(state, slice(t * size, (t + 1) * size), B),
                          _rows_of(inputs, slice(t * size, (t + 1) * size), B, dim=1))
            for t in range(self.tiles)]
        layouts, ready = self._layouts_of(*parts[0])
        # a graph's first call compiles it: alone, before the other tiles use it (its outputs
        # copied: a compiled graph's small outputs are its thread's, and the next tile may run
        # in this thread too)
        done = []
        if not ready:
            first = self._run(layouts, *parts[0])
            if first is None:  # its package is being built in the background: not yet
                return None
            done.append(tuple(t.clone() for t in first))
        # the graph's C++ runs without the GIL: the other tiles run in threads beside this one
        done += _threads.in_parallel([functools.partial(self._run, layouts, *part)
                                      for part in parts[len(done):]])
        # one tile's outputs as they came (a package's are copies, torchadp.aot.load; a compiled
        # graph's are its thread's until its next call there: the loop takes them out before)
        flat_state, records = done[0][:2] if len(done) == 1 else (
            torch.cat([d[i] for d in done], dim=-1) for i in (0, 1))
        new = layouts[0].unpack(flat_state)
        return {k: v for k, v in new.items() if k not in FLAGS}, layouts[2].unpack(records)

    def _prepare(self, state: dict, inputs: dict):
        """``(carried, groups)`` of one tile: the state with its flags, the inputs grouped."""
        groups = _input_groups(inputs)
        K = next(iter(next(iter(groups.values())).values())).shape[0]
        if K % self.stride:
            raise ValueError(f"a chunk of stride {self.stride} needs a multiple of it samples, "
                             f"got {K}")
        return {**state, **self._flags(state)}, groups

    def _layouts_of(self, carried: dict, groups: dict):
        """``(layouts, ready)``: the packings of one tile, and whether its graph has run.

        A new graph is made where the shapes differ from the last call's.
        """
        layouts = (Packing(carried, 1), tuple(Packing(g, 2) for g in groups.values()),
                   Packing(_record(self.step, carried), 1))
        shapes = (layouts[0].slices, tuple(p.slices for p in layouts[1]), layouts[2].slices)
        ready = self._compiled is not None and shapes == self._layouts
        if not ready:
            if shapes != self._layouts:
                self.key_path = None
            self._compiled, self._layouts = None, shapes
        return layouts, ready

    def _args(self, layouts, carried: dict, groups: dict) -> tuple:
        """The graph's inputs for one tile: ``(flat_state, flat_inputs)``."""
        dtype = carried["x"].dtype
        return (layouts[0].pack(carried, dtype),
                tuple(p.pack(g, dtype).unflatten(0, (-1, self.stride)) if self.stride > 1
                      else p.pack(g, dtype) for p, g in zip(layouts[1], groups.values())))

    def _run(self, layouts, carried: dict, groups: dict):
        """``(flat_state, flat_records)`` of the chunk over one tile's runs."""
        args = self._args(layouts, carried, groups)
        if self._compiled is None:
            self._compiled = self._build(layouts, args)
            if self._compiled is None:
                return None
        if self.packaged is not None:
            return self._compiled(*args)
        try:
            return self._compiled(*args)
        except Exception:  # noqa: BLE001  (anything torch.compile may raise)
            if OPTION not in self.options:
                raise
            # the stack allocation leans on inductor's internals: without it, once more
            self.options = {k: v for k, v in self.options.items() if k != OPTION}
            self._compiled = self._jit(self._graph(*layouts)[0])
            return self._compiled(*args)

    def _build(self, layouts, args):
        """The chunk's callable: a package (CPU, :mod:`torchadp.aot`) or ``torch.compile``'s.

        None where the package is being built in the background (``background``):
        the caller runs the samples otherwise, and a later call takes the package.
        """
        graph, sample = self._graph(*layouts)
        if self.device.type == "cpu":
            first = tuple(x[0, 0] if self.stride > 1 else x[0] for x in args[1])
            options = AOT_OPTIONS if self.step.unrolled else {**AOT_OPTIONS, **LARGE}
            runs = args[0].shape[-1]
            if self.step.unrolled and runs >= BATCH_LAST_RUNS:
                options = {**options, **LARGE, aot.BATCH_LAST: runs}
                graph.lead_joins = True
            key = {"stride": self.stride, "masked": self.masked}
            if self.key_path is None:  # the key is taken once: a fingerprint runs a sample
                self.key_path = aot.package_path(sample, args, (args[0], first), options, key)
            built = aot.packaged(graph, sample, args, (args[0], first), options, key=key,
                                 runners=self.tiles, path=self.key_path,
                                 wait=not self.background)
            if built is aot.PENDING:
                return None
            if built is not None:
                run, self.packaged = built
                return run
        return self._jit(graph)

    def _jit(self, graph):
        if self.options is None:
            self.options = with_stack_allocation(
                {**INDUCTOR_OPTIONS, **({} if self.step.unrolled else LARGE)}
            ) if self.device.type == "cpu" else {}
        # dynamo keeps compiled graphs per code object: a fresh copy of the code per chunk
        # keeps many loops in one process under its recompile limit, and lets a loop's
        # graph go with the loop
        fresh = types.FunctionType(graph.__code__.replace(), graph.__globals__, "chunk", None,
                                   graph.__closure__)
        return torch.compile(fresh, fullgraph=True, dynamic=False, options=self.options)

    def _flags(self, state: dict) -> dict:
        """The carried flags, all False: the gate's mask (gated critic), the faults (bounds)."""
        step, x = self.step, state["x"]
        gated = step.critic_law is not None and step.critic_gate is not None
        present = {"learning": gated, "bad": step.bounds is not None}
        return {k: torch.zeros(x.shape[0], dtype=torch.bool, device=x.device)
                for k in FLAGS if present[k]}

    def _graph(self, state_packing, input_packings, record_packing):
        """``(chunk, sample)``: the chunk as a function of the flat tensors, and one sample of it.

        ``sample(flat_state, xs)``: the records of one sample (``xs``: one
        sample's flat inputs); what :func:`torchadp.aot.fingerprint` runs.
        """
        step, masked, stride = self.step, self.masked, self.stride

        def sample(carry, xs):
            """One sample: the packed state and flags one sample on."""
            inputs = {}
            for packing, x in zip(input_packings, xs):
                inputs.update(packing.unpack(x))
            ref, feedforward, noise, probe, active = _body_inputs(inputs)
            state = state_packing.unpack(carry)
            new, out = step(state, ref, feedforward, noise, probe)
            if "bad" in state:
                new["bad"] = state["bad"] | out["bad"]
            if "learning" in state:
                new["learning"] = out["learning"]
            flat = state_packing.pack(new, carry.dtype)
            if masked:  # samples past the end of the run leave the state as it is
                flat = torch.where(active.reshape(1, 1), flat, carry)
            return flat

        def record(flat):
            return record_packing.pack(_record(step, state_packing.unpack(flat)), flat.dtype)

        def chunk(flat_state, flat_inputs):
            scan = internals.scan

            if stride == 1:
                def body(carry, xs):
                    flat = sample(carry, xs)
                    return flat, record(flat)
            else:
                def body(carry, xs):  # xs: ``stride`` samples' inputs
                    # the inner scan's per-sample outputs: none (an empty tensor)
                    flat, _ = scan(lambda c, x: (sample(c, x), c.new_zeros(0)), carry, xs)
                    return flat, record(flat)

            return scan(body, flat_state, flat_inputs)

        return chunk, lambda flat_state, xs: record(sample(flat_state, xs))
