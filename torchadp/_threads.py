"""How many threads the online loop uses, and setting torch's intra-op threads for one run."""

from __future__ import annotations

import os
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


def tiles(threads, batch_size: int) -> int:
    """How many threads a compiled chunk runs its batch in (equal tiles of the runs).

    ``'auto'``: one per core the process may use, at most one per
    :data:`TILE_RUNS` runs; an integer: that many, at most one per run; None:
    one (torch's intra-op threads inside the chunk's kernels instead). Then
    the largest count at most that which divides ``batch_size``.
    """
    if threads is None:
        return 1
    if threads == "auto":
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (
            os.cpu_count() or 1)
        want = min(cores, batch_size // TILE_RUNS)
    else:
        want = min(choose(threads, batch_size), batch_size)
    return next(t for t in range(max(want, 1), 0, -1) if batch_size % t == 0)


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
