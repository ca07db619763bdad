"""How many threads the online loop uses, and setting torch's intra-op threads for one run."""

from __future__ import annotations

import os
import queue
import threading
from concurrent.futures import Future, wait
from contextlib import contextmanager

import torch

#: below this batch size one thread is as fast as more: a step is a few hundred
#: small operations (measured on 2 cores: the same us/step on 1 and 2 threads
#: from 1 to 1024 runs, 2 threads 20% faster at 4096), and on a loaded machine
#: torch's default threads made small runs many times slower
SMALL_BATCH = 2048


def choose(threads, batch_size: int) -> int | None:
    """The thread count for a run: ``'auto'`` picks by ``batch_size``; None keeps torch's.

    ``'auto'``: 1 below :data:`SMALL_BATCH` runs, else None (torch's own setting).
    An integer >= 1 is used as given.
    """
    if threads is None:
        return None
    if threads == "auto":
        return 1 if batch_size < SMALL_BATCH else None
    if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
        raise ValueError(f"threads must be 'auto', None or a positive integer, got {threads!r}")
    return threads


#: the fewest runs a compiled chunk's thread takes (its tile of the batch). On the
#: 2-core machine two tiles ran a sample in 0.56 of one thread's time at 1024 runs
#: and 0.72 at 256; beside a process keeping a core busy, 0.83 at 1024 but 1.16
#: at 256 and 1.5 at 64 or 128 (``python -m benchmarks.threads --compiled``)
TILE_RUNS = 512


def tiles(threads, batch_size: int, least: int = TILE_RUNS) -> int:
    """How many threads a compiled chunk runs its batch in (equal tiles of the runs).

    ``'auto'``: one per core the process may use, at most one per ``least``
    (:data:`TILE_RUNS`) runs; an integer: that many, at most one per run;
    None: one (torch's intra-op threads inside the chunk's kernels instead).
    Then the largest count at most that which divides ``batch_size``.
    """
    want = workers(threads, batch_size // least if threads == "auto" else batch_size)
    return next(t for t in range(want, 0, -1) if batch_size % t == 0)


def workers(threads, jobs: int) -> int:
    """How many threads share ``jobs`` pieces of work: ``'auto'`` one per core the
    process may use, an integer that many (checked by :func:`choose`), None one; at most
    ``jobs``, at least one."""
    if threads is None:
        return 1
    if threads == "auto":
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (
            os.cpu_count() or 1)
        return max(min(cores, jobs), 1)
    return max(min(choose(threads, jobs), jobs), 1)


class _Worker(threading.Thread):
    """A thread kept for the process that runs the calls it is given, one after another."""

    def __init__(self):
        # a daemon: at the process's end it is waiting for work, and is not waited for
        super().__init__(name="torchadp-tile", daemon=True)
        self.calls = queue.SimpleQueue()
        self.start()

    def run(self):
        while True:
            call, future = self.calls.get()
            try:
                future.set_result(call())
            except BaseException as err:  # noqa: BLE001  (the caller's to raise)
                future.set_exception(err)


#: each calling thread's workers, kept: a pool of threads made for each call cost 1.5 ms a call
#: (a policy improvement's 4.5 ms rollouts in two tiles took 4.0 ms so, 2.5 ms with these)
_workers = threading.local()


def in_parallel(calls: list) -> list:
    """The results of ``calls`` (callables without arguments), run at the same time.

    The first runs in this thread, each other one in a thread of its own,
    kept for this thread's later calls, with this thread's intra-op thread
    count (a new thread has OpenMP's default) and grad mode. Each call has a
    thread to itself: a compiled graph's small outputs are its thread's (the
    next call in that thread writes them again). For work that releases the
    GIL (a compiled graph's C++). All have ended when this returns or raises.
    """
    if len(calls) <= 1:
        return [call() for call in calls]
    workers = getattr(_workers, "threads", [])
    workers += [_Worker() for _ in range(len(calls) - 1 - len(workers))]
    _workers.threads = workers
    rest = [_put(worker, call) for worker, call in zip(workers, calls[1:])]
    try:
        first = calls[0]()
    finally:
        wait(rest)
    return [first, *(future.result() for future in rest)]  # a thread's error raised here


def beside(call) -> Future:
    """``call`` (a callable without arguments) started in a thread of its own, its
    :class:`~concurrent.futures.Future` returned at once: work that goes on beside this
    thread's (it must release the GIL to gain anything). The thread is kept for this
    thread's later calls, which run one after another in it, with this thread's intra-op
    thread count and grad mode (as :func:`in_parallel`'s); it is not one of
    :func:`in_parallel`'s, so their calls do not wait behind it."""
    worker = getattr(_workers, "beside", None)
    if worker is None:
        worker = _workers.beside = _Worker()
    return _put(worker, call)


def _put(worker, call) -> Future:
    """``call`` queued on ``worker`` with this thread's intra-op threads and grad mode."""
    grad, threads = torch.is_grad_enabled(), torch.get_num_threads()

    def run():
        torch.set_num_threads(threads)
        with torch.set_grad_enabled(grad):  # thread-local, and a guard of a compiled graph
            return call()

    future = Future()
    worker.calls.put((run, future))
    return future


@contextmanager
def intra_op(threads: int | None):
    """Run the block with ``torch.set_num_threads(threads)``; restore the old count after."""
    old = torch.get_num_threads()
    if threads is None or threads == old:
        yield
        return
    torch.set_num_threads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(old)
