"""The compiled chunk built ahead of time, stored, and loaded without a trace.

``torch.compile`` traces a chunk's Python in every process (the paper's chunk:
3.4 s of dynamo tracing, after 2.5 s of importing dynamo and inductor), even
when inductor's disk cache then serves the C++. Here the chunk's graph is
exported once (``torch.export``), built by AOTInductor into a package
(``torch._inductor.aoti_compile_and_package``) and stored under a key; a later
process with the same key loads the package through the C++ loader
(``torch._C._aoti.AOTIModelPackageLoader``: 2 ms, no dynamo or inductor import).

The key is a fingerprint of what the graph computes: one eager sample of the
chunk's body run under a recording :class:`~torch.overrides.TorchFunctionMode`
(every torch call in order, its non-tensor arguments by value, the shapes and
dtypes of its tensors, and the values of tensors it did not make: the plant's,
the modules' and the laws' constants), with the inputs' shapes and dtypes, the
inductor options, the versions of torch and Python, and a hash of torchadp's
own sources. A user's plant or basis that changes (its code or its constants)
changes the key. Python that the sample does not reach (a branch taken only on
other values) is not seen; the eager step stays the reference, and the tests
hold the two together.

The packages (one file each, about 2 MB) live in ``$TORCHADP_CACHE_DIR``
(empty: none), else ``$XDG_CACHE_HOME/torchadp``, else ``~/.cache/torchadp``;
:func:`set_cache_dir` moves the cache for this process (``None``: no
packages; chunks compile with ``torch.compile`` in each process, the path
GPUs take too) and :func:`clear_cache` deletes the packages. Building one
costs about 15 s (the paper's chunk, cold); loading it 2 ms.
"""

from __future__ import annotations

import functools
import hashlib
import os
import platform
import sys
import tempfile
import warnings
from pathlib import Path

import torch
from torch.overrides import TorchFunctionMode

__all__ = ["cache_dir", "set_cache_dir", "clear_cache"]

SUFFIX = ".pt2"
_UNSET = object()
_chosen = _UNSET


def cache_dir() -> Path | None:
    """The directory of the stored packages; None when packaging is off (:func:`set_cache_dir`)."""
    if _chosen is not _UNSET:
        return _chosen
    path = os.environ.get("TORCHADP_CACHE_DIR")
    if path is None:
        return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "torchadp"
    return Path(path) if path else None


def set_cache_dir(path) -> None:
    """Store packages in the directory ``path`` (made when needed); None: build none.

    Overrides ``$TORCHADP_CACHE_DIR`` for this process. Without packages a
    compiled chunk is traced by ``torch.compile`` in each process.
    """
    global _chosen
    if path is not None and not isinstance(path, (str, os.PathLike)):
        raise ValueError(f"path must be a directory path or None, got {path!r}")
    _chosen = None if path is None else Path(path)


def clear_cache() -> int:
    """Delete the stored packages; returns how many there were."""
    root = cache_dir()
    if root is None or not root.is_dir():
        return 0
    found = list(root.glob(f"*{SUFFIX}"))
    for path in found:
        path.unlink(missing_ok=True)
    return len(found)


@functools.cache
def _sources_hash() -> str:
    """A hash of torchadp's own source files: a package built by other code is another key."""
    digest = hashlib.sha256()
    for path in sorted(Path(__file__).parent.rglob("*.py")):
        digest.update(path.relative_to(Path(__file__).parent).as_posix().encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()


class _Recorder(TorchFunctionMode):
    """Writes every torch call into ``digest``: the function, its arguments, constants by value."""

    def __init__(self, digest, known):
        super().__init__()
        self.digest, self.known = digest, known
        self.alive = []  # keeps recorded tensors from being freed, so no id is reused

    def _token(self, value):
        if isinstance(value, torch.Tensor):
            index = self.known.get(id(value))
            if index is None:  # not an input or a result of an earlier call: a constant
                index = self.known[id(value)] = len(self.known)
                self.alive.append(value)
                data = value.detach().cpu().contiguous().reshape(-1)
                body = hashlib.sha256(data.view(torch.uint8).numpy().tobytes()).hexdigest()
                return f"C{index}{tuple(value.shape)}{value.dtype}:{body}"
            return f"T{index}{tuple(value.shape)}{value.dtype}{value.device.type}"
        if isinstance(value, (list, tuple)):
            return "(" + ",".join(self._token(v) for v in value) + ")"
        if isinstance(value, dict):
            return "{" + ",".join(f"{k!r}:{self._token(v)}" for k, v in value.items()) + "}"
        if callable(value):
            return getattr(value, "__qualname__", type(value).__qualname__)
        return repr(value)

    def _mark(self, value):
        if isinstance(value, torch.Tensor):
            if id(value) not in self.known:
                self.known[id(value)] = len(self.known)
                self.alive.append(value)
        elif isinstance(value, (list, tuple)):
            for v in value:
                self._mark(v)

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        self.digest.update(f"{self._token(func)}{self._token(args)}{self._token(kwargs)};"
                           .encode())
        out = func(*args, **kwargs)
        self._mark(out)
        return out


def fingerprint(body, args: tuple, options: dict) -> str:
    """The key of the graph of ``body(*args)``: ``body`` is run once, eagerly, and recorded.

    ``args``: tensors and tuples of them (the graph's inputs).
    """
    digest = hashlib.sha256()
    flat = [a for arg in args for a in (arg if isinstance(arg, tuple) else (arg,))]
    for value in (torch.__version__, sys.version, platform.machine(), _sources_hash(),
                  sorted(options.items()), [(tuple(a.shape), a.dtype, a.device.type)
                                             for a in flat]):
        digest.update(repr(value).encode())
    recorder = _Recorder(digest, {id(a): i for i, a in enumerate(flat)})
    with torch.no_grad(), recorder:
        body(*args)
    return digest.hexdigest()[:32]


def build(graph, args: tuple, options: dict, path: Path) -> None:
    """Export ``graph(*args)`` and write its AOTInductor package to ``path``.

    The graph's constants (the modules' tensors the body reads) are stored in
    the package as its weights: AOTInductor cannot build a ``scan`` whose body
    reads constant tensors (torch 2.13: it copies them under fake tensors).
    """
    from torch._inductor import aoti_compile_and_package
    from torch.export.graph_signature import InputKind, InputSpec

    class Chunk(torch.nn.Module):
        def forward(self, *inputs):
            return graph(*inputs)

    program = torch.export.export(Chunk(), args, strict=True)
    specs = program.graph_signature.input_specs
    for i, spec in enumerate(specs):
        if spec.kind == InputKind.CONSTANT_TENSOR:
            program.state_dict[spec.target] = program.constants.pop(spec.target)
            specs[i] = InputSpec(InputKind.BUFFER, spec.arg, spec.target, persistent=True)
    path.parent.mkdir(parents=True, exist_ok=True)
    # written beside, then renamed: a process that stops mid-build leaves no half package
    with tempfile.TemporaryDirectory(dir=path.parent) as scratch, warnings.catch_warnings():
        warnings.filterwarnings("ignore", ".*LeafSpec", FutureWarning)  # torch's own, to torch
        built = aoti_compile_and_package(program, package_path=str(Path(scratch) / path.name),
                                         inductor_configs=options)
        os.replace(built, path)


def load(path: Path, runners: int = 1):
    """``run(*inputs) -> tuple`` of the package at ``path``, through the C++ loader only.

    ``runners``: how many threads may call it at once.
    """
    loader = torch._C._aoti.AOTIModelPackageLoader(str(path), "model", False, runners, -1)

    def run(*inputs):
        flat = [a for arg in inputs for a in (arg if isinstance(arg, tuple) else (arg,))]
        return tuple(loader.run(flat))
    return run
