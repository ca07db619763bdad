"""Lock files that hold a process's id: taken once, and taken over from a process that ended."""

from __future__ import annotations

import os
import time
from pathlib import Path


def pid_alive(pid: int) -> bool:
    """Whether the process ``pid`` runs (a zombie counts until it is waited for)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def claim(lock: Path) -> bool:
    """Take ``lock`` (a file holding this process's id); False where another process has it."""
    for _ in range(2):
        try:
            handle = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            if held(lock):
                return False
            lock.unlink(missing_ok=True)  # left by a process that ended: taken over
            continue
        with os.fdopen(handle, "w") as out:
            out.write(str(os.getpid()))
        return True
    return False


def held(lock: Path) -> bool:
    """Whether ``lock`` exists and the process it names still runs (a lock being written counts)."""
    try:
        pid = int(lock.read_text() or 0)
    except FileNotFoundError:
        return False
    except (OSError, ValueError):
        return lock.exists()
    return not pid or pid_alive(pid)


def wait(lock: Path, done=lambda: False, timeout: float | None = None) -> None:
    """Until ``lock`` is released or its holder has ended, ``done()`` is true, or ``timeout`` s."""
    end = None if timeout is None else time.monotonic() + timeout
    while not done() and held(lock) and (end is None or time.monotonic() < end):
        time.sleep(0.05)
