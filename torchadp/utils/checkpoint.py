"""Atomic checkpoint files."""

from __future__ import annotations

import os
from pathlib import Path

import torch

from .locks import pid_alive


def save_atomic(obj, path) -> Path:
    """``torch.save`` to ``path`` through a temporary file and a rename.

    A crash while saving leaves the previous file at ``path`` whole; the
    temporary file such a crash leaves behind is removed by the next save. A
    Ctrl-C while saving is a ``KeyboardInterrupt``, the previous file whole.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    for stale in path.parent.glob(f".{path.name}.*.tmp"):
        pid = stale.name[len(path.name) + 2:-len(".tmp")]
        if pid.isdigit() and not pid_alive(int(pid)):
            stale.unlink(missing_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as fh:
            try:
                torch.save(obj, fh)
            except RuntimeError as err:
                # a Ctrl-C inside torch's zip writer comes out of it as the writer's own error
                # on closing ('unexpected pos ...'): the interrupt is what happened
                if isinstance(err.__context__, KeyboardInterrupt):
                    raise err.__context__ from None
                raise
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path
