"""How many intra-op threads the online loop uses, and setting them for one run."""

from __future__ import annotations

from contextlib import contextmanager

import torch

#: below this batch size one thread is fastest: a step is a few hundred tiny
#: operations, and waking a second thread costs more than it saves (on a
#: loaded machine, many times more; see the README's speed section)
SMALL_BATCH = 64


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
