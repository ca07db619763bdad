"""The simulated loop's compiled chunks: how long each is, where it ends, and running one."""

from __future__ import annotations

import math
import time
import warnings

from ..compile import packages as aot
from .step import CompiledChunk

#: a chunk's records are kept under this many numbers
_CHUNK_RECORD_NUMBERS = 4_000_000
#: samples per chunk at most: between two chunks the loop's bookkeeping (packing the state,
#: booking and logging the records, the guard) costs 1 to 2 ms, as much as a chunk of 1000
#: samples of one run computes (the paper's run, 20,000 samples: 0.086 s in chunks of 1000,
#: 0.062 s in chunks of 5000); longer, a fault's eager replay from the chunk's start grows
CHUNK_MAX_STEPS = 5000
#: with compile='auto', a chunk's package asked for in the background is built after the run
#: (beside it, a build slowed the paper's eager run two to three times) unless the run's eager
#: remainder would take longer than this, s: then it is built at once and the run turns
#: compiled when it is there (a build takes 15 to 30 s on this project's 2-core machine)
BUILD_PAYS_S = 60.0


def chunk_steps(chunk_steps, B, ident, critic, record_every, checkpoint_steps, N,
                record_stride=1) -> int:
    """Samples per chunk: as given, or the default of :class:`~torchadp.OnlineLoop`'s ``chunk_steps``."""
    if chunk_steps is not None:
        if isinstance(chunk_steps, bool) or not isinstance(chunk_steps, int) or chunk_steps < 1:
            raise ValueError(f"chunk_steps must be a positive integer, got {chunk_steps!r}")
        return chunk_steps
    n, m, p, l = ident.n, ident.m, ident.p, critic.l
    per_record = B * (n + m + p * n + l + p * p + l * l + 2)  # every record_stride-th sample
    steps = max(1, min(CHUNK_MAX_STEPS, _CHUNK_RECORD_NUMBERS * record_stride // per_record))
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


class ChunkRunner:
    """Runs a simulated loop's samples in compiled chunks of ``K`` (:class:`~torchadp.runtime.step.CompiledChunk`).

    Chunks are aligned to the run (resuming mid-chunk gives the same
    arithmetic) and end at every multiple of the ``periods`` (checkpoints,
    improvements). A whole chunk runs the unmasked graph; one that ends early
    a masked graph, built when first needed.

    Parameters
    ----------
    step : OnlineStep
        The unrolled step (``unrolled=True``).
    K, N : int
        Samples per chunk, and in the run.
    periods : list of int
        Sample periods at which chunks end.
    tiles, stride : int
        As for :class:`~torchadp.runtime.step.CompiledChunk`.
    fall_back : bool
        ``compile='auto'``: on an error building or running a graph, warn and
        go eager instead of raising; and a package not stored yet is built in
        a background process, the samples running eagerly until it is there
        (:attr:`compiled_from`: the first sample run compiled).
    """

    def __init__(self, step, device, K: int, N: int, periods, tiles: int, stride: int,
                 fall_back: bool):
        self.step, self.device, self.K, self.N = step, device, K, N
        self.periods, self.tiles, self.fall_back = list(periods), tiles, fall_back
        self.chunk = CompiledChunk(step, device, tiles=tiles, stride=stride, background=fall_back)
        self.part = None  # the masked chunk, for chunks that end early
        self.compiled_from = None
        self._pending = None  # (sample, time) of the last call that found no package yet

    @classmethod
    def of_loop(cls, step, length, periods, N, log_every, record_every, tiles,
                fall_back) -> "ChunkRunner":
        """The runner of a loop's options: the chunk length, and records of the booked samples only.

        ``length``: the loop's ``chunk_steps``; ``log_every``: 0 or False where nothing is logged.
        """
        ident, critic = step.controller.identifier, step.controller.critic
        # the samples the loop books are multiples of this: the chunk records only those
        booked = math.gcd(record_every, log_every or 0)
        K = chunk_steps(length, ident.batch_size, ident, critic, record_every,
                           math.gcd(*periods) if periods else None, N, booked)
        return cls(step, ident.A.device, K, N, periods, tiles, math.gcd(K, booked), fall_back)

    def end(self, i: int):
        """The last sample of the chunk that starts at ``i``; None where there is no chunk."""
        if self.chunk is None:
            return None
        last = min(self.N, (i - 1) // self.K * self.K + self.K)
        for period in self.periods:
            last = min(last, -(-i // period) * period)
        return last

    def _pays(self, chunk, first: int) -> None:
        """Start the chunk's deferred build now where the eager rest of the run would outlast it."""
        now = time.perf_counter()
        if self._pending is not None and first > self._pending[0]:
            per_step = (now - self._pending[1]) / (first - self._pending[0])
            if (self.N - first) * per_step > BUILD_PAYS_S:
                aot.start_now(chunk.key_path)
        self._pending = (first, now)

    def run(self, first: int, last: int, state: dict, inputs: dict):
        """``(state, records)`` after samples ``first .. last``; None on a fault, a failure, or a
        package still being built in the background (the loop runs those samples eagerly).

        ``inputs``: :meth:`~torchadp.runtime.simulator.SimulatedPlant.chunk_inputs`, padded to ``K``.
        On a failure with ``fall_back`` the runner goes (:attr:`chunk` None).
        """
        count = last - first + 1
        if count == self.K:
            inputs = {k: v for k, v in inputs.items() if k != "active"}
            chunk = self.chunk
        else:
            if self.part is None:
                self.part = CompiledChunk(self.step, self.device, masked=True, tiles=self.tiles,
                                          background=self.fall_back)
            chunk = self.part
        try:
            done = chunk(state, inputs)
        except Exception as err:  # noqa: BLE001  (anything torch.compile may raise)
            if not self.fall_back:
                raise
            warnings.warn(f"compile='auto': the loop could not be compiled ({type(err).__name__}: "
                          f"{str(err).splitlines()[0][:200]}); running eagerly", RuntimeWarning,
                          stacklevel=5)
            self.chunk = None
            return None
        if done is None:  # its package is being built in the background, or will be
            self._pays(chunk, first)
            return None
        new, ys = done
        if "bad" in ys and bool(ys["bad"].any()):  # any fault up to each recorded sample
            return None
        if self.compiled_from is None:
            self.compiled_from = first
        return new, ys
