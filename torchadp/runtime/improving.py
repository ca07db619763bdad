"""The policy improvement off the real-time controller's deadline: each search in a worker.

:class:`SearchWorker` runs :meth:`PolicyImprovement.improve
<torchadp.improvement.PolicyImprovement.improve>` on a snapshot of the
identified model, in a thread or a process, on copies of the modules and laws
the worker holds: nothing the controller's samples write is read there. The
controller (:class:`~torchadp.SampledController`) takes the snapshots and the
results between samples; :func:`search` is the whole of a worker's work.
"""

from __future__ import annotations

import collections
import concurrent.futures
import copy
import os
import pickle
import struct
import subprocess
import sys
import threading
import time
from typing import NamedTuple

import torch

from ..optim.base import EIGENVALUE_KEYS

#: where a search runs
MODES = ("thread", "process")


#: the keys of the controller's packed state (:meth:`ControllerState.live
#: <torchadp.runtime.controller_state.ControllerState.live>`) a search reads
SEARCHED = ("C_hat", "W_hat")
LAW = "identifier_law."


def snapshot(state, packing, improvement, t: float, scale, among=None) -> dict:
    """What a search reads, copied: the controller's packed state and the improvement's.

    ``state (width, B)`` is the controller's packed state, ``packing`` its
    layout (:class:`~torchadp.runtime.step.Packing`); ``scale (B,)`` the error
    scale. The improvement's record of earlier calls (``history``) stays with
    the caller: a search adds at most one entry, returned with its result.
    """
    kept = {k: v.clone() if isinstance(v, torch.Tensor) else copy.deepcopy(v)
            for k, v in improvement.state_dict().items() if k != "history"}
    return {"state": state.clone(), "packing": packing, "improvement": kept, "t": float(t),
            "scale": scale.clone(), "among": among}


def search(controller, identifier_law, reference, improvement, snap: dict) -> dict:
    """One improvement on a worker's own modules, from the snapshot ``snap`` (:func:`snapshot`).

    Returns ``{'W_hat', 'taken', 'improvement', 'record', 'search_s'}``: the
    weights after it (new where ``taken``), the improvement's state after it,
    its record of the call (None where no run was ready) and its wall time.
    """
    started = time.perf_counter()
    values = snap["packing"].unpack(snap["state"])
    with torch.no_grad():
        controller.identifier.C_hat.copy_(values["C_hat"])
        controller.critic.W_hat.copy_(values["W_hat"])
    if identifier_law is not None:
        law_state = identifier_law.state[identifier_law.estimate]
        for key in EIGENVALUE_KEYS:  # (of the worker's previous state: computed again)
            law_state.pop(key, None)
        law_state.update({k[len(LAW):]: v.clone() for k, v in values.items()
                          if k.startswith(LAW)})
    improvement.load_state_dict({**snap["improvement"], "history": []})
    taken = improvement.improve(controller, identifier_law, snap["t"], reference, snap["scale"],
                                among=snap["among"])
    state = improvement.state_dict()
    history = state.pop("history")
    return {"W_hat": controller.critic.W_hat.detach().clone(), "taken": taken,
            "improvement": state, "record": history[-1] if history else None,
            "search_s": time.perf_counter() - started}


def _mapped(obj, leaf):
    """``obj`` with ``leaf`` applied to each value inside its dicts, lists and tuples."""
    if isinstance(obj, dict):
        return {k: _mapped(v, leaf) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)) and not hasattr(obj, "_fields"):
        return type(obj)(_mapped(v, leaf) for v in obj)
    return leaf(obj)


def _wire(obj):
    """``obj`` with its tensors as ``(numpy array, device)``: pickled many times faster."""
    return _mapped(obj, lambda v: _Tensor(v.detach().cpu().numpy(), str(v.device))
                   if isinstance(v, torch.Tensor) else v)


def _unwire(obj):
    return _mapped(obj, lambda v: torch.from_numpy(v.array).to(v.device)
                   if isinstance(v, _Tensor) else v)


class _Tensor(NamedTuple):
    array: object
    device: str


def worker_cores(cores=None) -> set:
    """The cores a worker runs on: ``cores`` checked, by default the last this process may use."""
    allowed = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    if cores is None:
        return set(allowed[-1:])
    try:
        cores = {int(c) for c in cores}
    except (TypeError, ValueError):
        raise ValueError(f"improve_cores must be a set of core numbers, got {cores!r}") from None
    if not cores or (allowed and not cores <= set(allowed)):
        raise ValueError(f"improve_cores must be some of the cores this process may use "
                         f"({allowed}), got {sorted(cores)}")
    return cores


def _on_cores(cores=()) -> None:
    """This thread (Linux: a thread has its own affinity and policy) on ``cores``."""
    if cores and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(threading.get_native_id(), cores)


#: a frame on the process worker's pipes: its length, then a pickle
_FRAME = struct.Struct("<Q")


def _write(stream, obj) -> None:
    data = pickle.dumps(_wire(obj), protocol=pickle.HIGHEST_PROTOCOL)
    stream.write(_FRAME.pack(len(data)) + data)
    stream.flush()


def _read(stream):
    """The next frame's object; None at the end of the stream."""
    head = _exactly(stream, _FRAME.size)
    return None if head is None else _unwire(pickle.loads(_exactly(stream,
                                                                   _FRAME.unpack(head)[0])))


def _exactly(stream, size: int):
    """``size`` bytes of ``stream`` (an unbuffered pipe may give fewer a read); None at its end."""
    data = b""
    while len(data) < size:
        more = stream.read(size - len(data))
        if not more:
            return None
        data += more
    return data


#: the worker process's program: at the lowest priority from its first step (its imports
#: take a core for seconds), then :func:`serve`
_SERVE = """import os
try:
    os.sched_setaffinity(0, {cores})
except (AttributeError, OSError):
    pass
try:  # below every ordinary process: it runs on what the controller leaves
    os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
except (AttributeError, OSError):
    try:
        os.nice(19)
    except OSError:
        pass
from torchadp.runtime.improving import serve
serve()
"""


def serve() -> None:
    """A process worker's life: its held objects, then one search per snapshot until the end.

    Started by :class:`SearchWorker` as ``python -c`` (not ``multiprocessing``:
    its ``spawn`` runs the caller's main module again, which a script
    without an ``if __name__ == '__main__'`` guard does not survive). It
    answers ``('ready', None)`` once its objects are loaded.
    """
    requests, replies = sys.stdin.buffer, sys.stdout.buffer
    sys.stdout = sys.stderr  # (whatever the search prints stays off the replies' pipe)
    # (the program above put it on its cores: the threads of its search, 'auto': one per
    # core, keep off the controller's)
    torch.set_num_threads(1)
    held = _read(requests)
    _write(replies, ("ready", None))
    while (snap := _read(requests)) is not None:
        try:
            reply = ("result", search(*held, snap))
        except BaseException as error:  # noqa: BLE001  (handed to the controller, reported)
            reply = ("error", error)
        try:
            _write(replies, reply)
        except BrokenPipeError:  # the controller has closed: nobody waits for it
            return


class _Reply(concurrent.futures.Future):
    """A process worker's reply, read from its pipe when asked whether it is done.

    No thread of the controller's process waits on the pipe: a reply is read
    (and unpickled) in the call that asks, between two samples.
    """

    def __init__(self, worker):
        super().__init__()
        self._worker = worker

    def done(self) -> bool:
        if not super().done():
            self._worker.poll(0.0)
        return super().done()

    def exception(self, timeout=None):
        if not super().done():
            self._worker.poll(timeout)
        return super().exception(0)


class _ProcessWorker:
    """The worker process (:func:`serve`), its snapshots and replies on its pipes."""

    def __init__(self, held, cores):
        try:
            held_bytes = pickle.dumps(held)
        except Exception as error:  # (pickling raises several kinds)
            raise ValueError(f"improve_in='process' needs modules, laws, a reference and a "
                             f"policy improvement that pickle: {error}") from error
        # this process's import path: a reference or basis pickled by its module's name loads
        env = {**os.environ, "PYTHONPATH": os.pathsep.join(p or os.getcwd() for p in sys.path)}
        self._process = subprocess.Popen(
            [sys.executable, "-c", _SERVE.format(cores=sorted(cores))],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env, bufsize=0)
        self._process.stdin.write(_FRAME.pack(len(held_bytes)) + held_bytes)
        self._process.stdin.flush()
        # ready before the controller's first sample: its imports (seconds of a core, its
        # pages read) stay out of the samples
        if _read(self._process.stdout) != ("ready", None):
            raise RuntimeError(f"the policy improvement's worker process did not start "
                               f"(exit {self._process.wait()})")
        self._waiting = collections.deque()

    def poll(self, timeout) -> None:
        """Read the replies that have come (waiting up to ``timeout`` s for one; None: for ever)."""
        import select

        out = self._process.stdout
        while self._waiting and select.select([out], [], [], timeout)[0]:
            reply = _read(out)
            future = self._waiting.popleft()
            if reply is None:  # the process ended
                future.set_exception(RuntimeError(f"the policy improvement's worker process "
                                                  f"ended (exit {self._process.wait()})"))
            elif reply[0] == "result":
                future.set_result(reply[1])
            else:
                future.set_exception(reply[1])
            timeout = 0.0

    def submit(self, snap) -> concurrent.futures.Future:
        future = _Reply(self)
        self._waiting.append(future)
        try:
            _write(self._process.stdin, snap)
        except (BrokenPipeError, OSError) as error:
            self._waiting.remove(future)
            future.set_exception(RuntimeError(f"the policy improvement's worker process ended: "
                                              f"{error}"))
        return future

    def shutdown(self, **_):
        """End the process (a search under way is dropped: nothing of it is kept)."""
        for pipe in (self._process.stdin, self._process.stdout):
            try:
                pipe.close()
            except OSError:
                pass
        self._process.terminate()
        self._process.wait(10)


class SearchWorker:
    """One search at a time, off the caller's thread: ``submit(snapshot) -> Future``.

    ``mode='thread'``: a thread of this process, at its priority; it shares
    the interpreter's lock with the controller's samples, so its Python
    steps between torch calls can delay a sample by that long.
    ``mode='process'``: a process of its own (:func:`serve`; the modules,
    laws, reference and improvement must pickle), at the lowest priority,
    on one core, with one torch thread; its snapshots and results cross
    pipes, read between samples.
    Either holds its own copies of the modules, laws and improvement, taken at
    construction, and runs on ``cores`` (:func:`worker_cores`): keep the
    controller's thread off them (``os.sched_setaffinity``) and the search
    never takes its core. What a search costs the samples, in a process
    and in a thread: ``python -m benchmarks.controller_latency --improve
    none thread process`` (figures in ``docs/real-plant.md``).
    """

    def __init__(self, controller, identifier_law, reference, improvement, mode: str = "process",
                 cores=None):
        if mode not in MODES:
            raise ValueError(f"improve_in must be one of {MODES}, got {mode!r}")
        cores = worker_cores(cores)
        self.mode = mode
        held = copy.deepcopy((controller, identifier_law, improvement))
        held = (held[0], held[1], reference, held[2])
        if mode == "thread":
            self._held = held
            self._pool = concurrent.futures.ThreadPoolExecutor(
                1, thread_name_prefix="torchadp-improvement", initializer=_on_cores,
                initargs=(cores,))
        else:
            self._pool = _ProcessWorker(held, cores)

    def submit(self, snap: dict) -> concurrent.futures.Future:
        if self.mode == "thread":
            return self._pool.submit(search, *self._held, snap)
        return self._pool.submit(snap)

    def close(self) -> None:
        """Stop the worker; a search under way is left to finish and its result dropped."""
        self._pool.shutdown(wait=False, cancel_futures=True)
