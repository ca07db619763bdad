"""How many intra-op threads the online loop uses, and setting them for one run."""

from __future__ import annotations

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
