"""Compiled graphs built ahead of time, stored, and loaded without a trace.

``torch.compile`` traces a graph's Python in every process (the paper's
chunk: 3.4 s of dynamo tracing, after 2.5 s of importing dynamo and
inductor), even when inductor's disk cache then serves the C++. Here a graph
(the loop's chunk, :class:`torchadp.runtime.step.CompiledChunk`; the policy
improvement's rollouts, :mod:`torchadp.improvement.sensitivity`) is exported
once (``torch.export``), built by AOTInductor into a package
(``torch._inductor.aoti_compile_and_package``) and stored under a key; a later
process with the same key loads the package's model library and calls it
through its C interface (:func:`load`: milliseconds, no dynamo or inductor
import, the GIL released while it runs).

The key is a fingerprint of what the graph computes: a part of its work (one
sample, one step) run eagerly under a recording
:class:`~torch.overrides.TorchFunctionMode` (every torch call in order, its
non-tensor arguments by value, the shapes and dtypes of its tensors, and the
values of tensors it did not make: the plant's, the modules' and the laws'
constants), with the inputs' shapes and dtypes, the inductor options, the
versions of torch and Python, the CPU's SIMD (a cache shared by machines
whose CPUs differ keeps a package per instruction set), and a hash of
torchadp's own sources. A user's
plant or basis that changes (its code or its constants) changes the key.
Python that the recorded part does not reach (a branch taken only on other
values) is not seen; the eager code stays the reference, and the tests hold
the two together.

The packages (one file each, about 2 MB, and its unpacked library) live in
``$TORCHADP_CACHE_DIR`` (empty: none), else ``$XDG_CACHE_HOME/torchadp``,
else ``~/.cache/torchadp``; :func:`set_cache_dir` moves the cache for this
process (``None``: no packages; the chunk compiles with ``torch.compile`` in
each process, the path GPUs take too, and the improvement differentiates by
autograd) and :func:`clear_cache` deletes the packages. Building one costs
10 to 30 s (the paper's chunk about 15 s, cold); loading it 2 ms. The builds
share one compiled object of AOTInductor's runtime interface, kept beside the
packages (:mod:`torchadp.compile.aoti_interface`: 5 s of ``g++`` a build, after the
first).

A build can go on in a background process (:func:`build_later`: on Linux, a
fork of the process that needs it, detached): ``packaged(..., wait=False)``
starts one and returns :data:`PENDING`, so that a first run goes on without
the package (eagerly) and a later one loads it; :func:`prepare` starts one
that the process will wait for, so that a first run that needs two packages
builds them side by side. :func:`wait_for_builds` waits for those under way.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import math
import os
import platform
import sys
import tempfile
import warnings
import weakref
from pathlib import Path

import torch
from torch.overrides import TorchFunctionMode

from ..utils import locks
from . import aoti_interface as _aoti_interface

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
        path.with_suffix(".so").unlink(missing_ok=True)  # its unpacked model library
    for path in root.glob("*.failed"):  # background builds that failed: tried again
        path.unlink(missing_ok=True)
    for path in root.glob(f"{_aoti_interface.PREFIX}*.o"):  # what the builds share
        path.unlink(missing_ok=True)
    return len(found)


@functools.cache
def _sources_hash() -> str:
    """A hash of torchadp's own source files: a package built by other code is another key."""
    digest = hashlib.sha256()
    for path in sorted(Path(__file__).parents[1].rglob("*.py")):
        digest.update(path.relative_to(Path(__file__).parents[1]).as_posix().encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()


class _Recorder(TorchFunctionMode):
    """Writes every torch call into ``digest``: the function, its arguments, constants by value."""

    def __init__(self, digest, inputs):
        super().__init__()
        self.digest = digest
        # each tensor seen, by id: the inputs and the calls' results numbered in the order they
        # came, their tokens written at their first use and kept (most arguments are such)
        self.tokens = {}
        self.alive = []  # keeps recorded tensors from being freed, so no id is reused
        for value in inputs:
            self._mark(value)

    def _constant(self, value):
        """A tensor neither an input nor a result of an earlier call: its token holds its values."""
        index = len(self.tokens)
        try:
            data = value.detach().cpu().contiguous().reshape(-1)
            body = hashlib.sha256(data.view(torch.uint8).numpy().tobytes()).hexdigest()
            token = f"C{index}{tuple(value.shape)}{value.dtype}:{body}"
        except RuntimeError:  # a transform's wrapper (inside vmap): made of inputs
            token = f"V{index}{tuple(value.shape)}{value.dtype}"
        self.tokens[id(value)] = token
        self.alive.append(value)
        return token

    def _token(self, value):
        if isinstance(value, torch.Tensor):
            token = self.tokens.get(id(value))
            if token is None:
                return self._constant(value)
            if type(token) is int:
                token = self.tokens[id(value)] = (f"T{token}{tuple(value.shape)}{value.dtype}"
                                                  f"{value.device.type}")
            return token
        if isinstance(value, (list, tuple)):
            return "(" + ",".join([self._token(v) for v in value]) + ")"
        if isinstance(value, dict):
            return "{" + ",".join([f"{k!r}:{self._token(v)}" for k, v in value.items()]) + "}"
        if callable(value):
            return getattr(value, "__qualname__", type(value).__qualname__)
        return repr(value)

    def _mark(self, value):
        if isinstance(value, torch.Tensor):
            if id(value) not in self.tokens:
                self.tokens[id(value)] = len(self.tokens)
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
    flat = _flat(args)
    for value in (torch.__version__, sys.version, platform.machine(),
                  torch.backends.cpu.get_cpu_capability(), _sources_hash(),
                  sorted(options.items()), [(tuple(a.shape), a.dtype, a.device.type)
                                             for a in flat]):
        digest.update(repr(value).encode())
    recorder = _Recorder(digest, flat)
    with torch.no_grad(), recorder:
        body(*args)
    return digest.hexdigest()[:32]


def export(graph, args: tuple):
    """``graph(*args)`` exported (strict), its constant tensors made the program's weights.

    AOTInductor cannot build a ``scan`` whose body reads constant tensors
    (torch 2.13: it copies them under fake tensors), so the modules' tensors
    the body reads go into the package as its weights.
    """
    from torch.export.graph_signature import InputKind, InputSpec

    class Chunk(torch.nn.Module):
        def forward(self, *inputs):
            return graph(*inputs)

    # a graph with a torch.func transform in it (a vector-Jacobian product) says how it is
    # traced to aten operations: dynamo's export does not take the transform (torch 2.13)
    aten_graph = getattr(graph, "aten_graph", None)
    if aten_graph is not None:
        graph = aten_graph(*args)
    # an export that fails may leave the grad mode changed: restored on the way out
    with torch.set_grad_enabled(torch.is_grad_enabled()):
        program = torch.export.export(Chunk(), args, strict=True)
    specs = program.graph_signature.input_specs
    for i, spec in enumerate(specs):
        if spec.kind == InputKind.CONSTANT_TENSOR:
            program.state_dict[spec.target] = program.constants.pop(spec.target)
            specs[i] = InputSpec(InputKind.BUFFER, spec.arg, spec.target, persistent=True)
    small = {spec.arg.name: program.state_dict[spec.target] for spec in specs
             if spec.kind in (InputKind.BUFFER, InputKind.PARAMETER)
             and spec.target in program.state_dict
             and program.state_dict[spec.target].numel() <= INLINE_ENTRIES}
    for node in list(program.graph_module.graph.nodes):
        if _is_scan(node):
            for arg in [a for a in node.args[3] if getattr(a, "name", None) in small]:
                _inline(program.graph_module, node, list(node.args[3]).index(arg),
                        small[arg.name])
    _small_products(program.graph_module)
    if getattr(graph, "lead_joins", False):
        _lead_joins(program.graph_module)
    program.graph_module.recompile()
    return program


def _lead_joins(module) -> None:
    """Each ``stack``/``cat`` of ``module``'s graphs (its loops' too) built with dim 0 last in memory.

    ``join(parts, d)`` with ``d > 0`` becomes ``join(parts moved so dim 0 is
    last, d - 1)`` moved back: the same values, in a buffer whose rows are
    the parts' dim 0. Inductor builds a join into a buffer of its own on CPU,
    laid out as the join's shape: a basis's features stacked along their last
    dimension (``(R, F)``) are written a number at a time, ``F`` apart, and
    read so. A graph whose rollouts lie last (:mod:`torchadp.improvement.sensitivity`),
    or a chunk built with its runs last (:data:`torchadp.runtime.step.BATCH_LAST_RUNS`),
    says so by ``graph.lead_joins = True``; its joins then write and read whole
    rows of rollouts or runs, in SIMD.
    """
    aten = torch.ops.aten

    def rows_first(node, add):
        parts = list(node.args[0])
        vals = [part.meta.get("val") for part in parts]
        out = node.meta.get("val")
        if out is None or any(v is None or v.ndim == 0 for v in vals):
            return None
        dim = (node.args[1] if len(node.args) > 1 else node.kwargs.get("dim", 0)) % out.ndim
        if dim == 0:  # (along a later dimension the parts share their first size)
            return None
        moved = [add(aten.permute.default, (part, [*range(1, v.ndim), 0]), v)
                 for part, v in zip(parts, vals)]
        joined = add(node.target, (moved, dim - 1), out)
        return add(aten.permute.default, (joined, [out.ndim - 1, *range(out.ndim - 1)]), out)

    _rewrite(module, (aten.stack.default, aten.cat.default), rows_first)


def _rewrite(module, targets, rewrite) -> None:
    """Each call of one of ``targets`` in ``module``'s graphs (its loops' too) replaced by
    what ``rewrite(node, add)`` makes before it (``add(op, args, like)``: :func:`_call`);
    left as it is where that returns None."""
    for owner in module.modules():
        if not isinstance(owner, torch.fx.GraphModule):
            continue
        graph = owner.graph
        add = functools.partial(_call, graph)
        for node in list(graph.nodes):
            if node.op != "call_function" or node.target not in targets:
                continue
            with graph.inserting_before(node):
                made = rewrite(node, add)
            if made is not None:
                node.replace_all_uses_with(made)
                graph.erase_node(node)
        owner.recompile()


def _call(graph, op, args, like):
    """A new node ``op(*args)`` of ``graph``, with the value inductor reads its shape from
    (made under the fake mode of ``like``, a node's value)."""
    made = graph.call_function(op, args)
    with like.fake_mode:
        made.meta["val"] = op(*torch.fx.node.map_arg(args, lambda n: n.meta["val"]))
    return made


#: a matrix product of at most this many multiply-adds is written as a multiply and a sum
#: (:func:`_small_products`)
SMALL_PRODUCT = 4096
#: the products it rewrites (a module's ``@`` is ``matmul`` in an exported graph); with
#: both operands matrices or batches of them
PRODUCTS = (torch.ops.aten.matmul.default, torch.ops.aten.mm.default, torch.ops.aten.bmm.default)


def _small_products(module) -> None:
    """Each small ``mm``/``bmm`` of ``module``'s graphs (its loops' too) as a multiply and a sum.

    Inductor calls torch's ``mm`` for a matrix product on CPU: at a plant's
    ``(1, 8) @ (8, 8)`` that is a dispatcher call for 64 multiply-adds, and any
    such call turns the graph's stack allocation off (AOTInductor's array-ref
    wrapper takes no extern kernel), leaving each of a sample's temporaries to
    ``malloc`` (:mod:`torchadp.compile.inductor`). Written as ``sum(a[..., :, :,
    None] * b[..., None, :, :], -2)``, a product of at most
    :data:`SMALL_PRODUCT` multiply-adds fuses with its neighbours: the same
    products, summed in the order of inductor's reduction.
    """
    aten = torch.ops.aten

    def multiply_and_sum(node, add):
        a, b = node.args
        va, vb, out = a.meta.get("val"), b.meta.get("val"), node.meta.get("val")
        if va is None or vb is None or out is None or va.ndim < 2 or vb.ndim < 2 or not all(
                isinstance(d, int) for d in (*va.shape, *vb.shape)):
            return None
        if math.prod(out.shape) * va.shape[-1] > SMALL_PRODUCT:
            return None
        product = add(aten.mul.Tensor, (add(aten.unsqueeze.default, (a, -1), va),
                                        add(aten.unsqueeze.default, (b, -3), vb)), va)
        return add(aten.sum.dim_IntList, (product, [-2]), va)

    _rewrite(module, PRODUCTS, multiply_and_sum)


#: a loop body's constant tensors of at most this many entries are written into its code
#: (:func:`_inline`); larger ones stay inputs of the loop
INLINE_ENTRIES = 64


def _is_scan(node) -> bool:
    return node.op == "call_function" and node.target is torch.ops.higher_order.scan


def _inline(owner, scan, index: int, value: torch.Tensor) -> None:
    """Write ``value``, additional input ``index`` of ``scan`` (a node of ``owner``), into its body.

    AOTInductor runs a ``scan`` as a C++ loop that makes a tensor handle for
    each of the body's inputs at every iteration, on the heap: the paper's
    chunk passed its 8 constants (``A``, ``B``, ``Q``, ``R``, the basis's
    exponents, the fault bounds; 35 numbers) so, which was a fifth of a
    packaged sample's 3.1 us. Made from literals inside the body
    (``scalar_tensor`` and ``stack``), they become numbers in its kernels. A
    scan inside the body that takes the constant gets it the same way. The
    numbers are the same to the last bit.
    """
    body = getattr(owner, scan.args[0].target)
    holders = [n for n in body.graph.nodes if n.op == "placeholder"]
    holder = holders[len(scan.args[1]) + len(scan.args[2]) + index]
    made = None
    for user in list(holder.users):
        if _is_scan(user) and holder in user.args[3]:
            _inline(body, user, list(user.args[3]).index(holder), value)
        if holder in user.all_input_nodes:
            if made is None:
                made = _literal(body.graph, value, holder.meta["val"],
                                next(n for n in body.graph.nodes if n.op != "placeholder"))
            user.replace_input_with(holder, made)
    body.graph.erase_node(holder)
    body.recompile()
    extra = list(scan.args[3])
    del extra[index]
    scan.args = (*scan.args[:3], tuple(extra), *scan.args[4:])


def _literal(graph, value: torch.Tensor, like, before):
    """Nodes of ``graph``, before ``before``, making ``value`` from its numbers (``like``: fake)."""
    aten = torch.ops.aten

    def add(op, args, kwargs=None):
        node = graph.call_function(op, args, kwargs or {})
        with like.fake_mode:  # the value inductor reads the node's shape and dtype from
            node.meta["val"] = op(*torch.fx.node.map_arg(args, lambda n: n.meta["val"]),
                                  **(kwargs or {}))
        return node

    with graph.inserting_before(before):
        numbers = [add(aten.scalar_tensor.default, (v,), {"dtype": value.dtype,
                                                          "device": like.device})
                   for v in value.detach().cpu().reshape(-1).tolist()]
        return add(aten.view.default, (add(aten.stack.default, (numbers,)), list(value.shape)))


#: an ``options`` entry of :func:`packaged` that is torchadp's, not inductor's: the number
#: of runs whose buffers are laid out runs last (:func:`torchadp.compile.inductor.batch_last`)
BATCH_LAST = "torchadp.batch_last"


def compile_program(program, options: dict, path: Path) -> None:
    """Write the AOTInductor package of the exported ``program`` to ``path``.

    Inductor's temporaries go on the C++ stack where it can
    (:mod:`torchadp.compile.inductor`); built without that where it fails.
    ``options[BATCH_LAST]`` (when set): the buffers of that many rows laid out
    rows last, and inductor's own graph cache not used (it keys the graph and
    the options, not the layout; the package is this build's cache).
    """
    from torch._inductor import aoti_compile_and_package

    from .inductor import batch_last, fresh_vec_isa, with_stack_allocation

    options = dict(options)
    runs = options.pop(BATCH_LAST, 0)
    if runs:
        options["fx_graph_cache"] = False

    def write(configs):
        fresh_vec_isa()
        path.parent.mkdir(parents=True, exist_ok=True)
        # written beside, then renamed: a process that stops mid-build leaves no half package
        with tempfile.TemporaryDirectory(dir=path.parent) as scratch, \
                warnings.catch_warnings(), _aoti_interface.shared(path.parent), batch_last(runs):
            warnings.filterwarnings("ignore", ".*LeafSpec", FutureWarning)  # torch's own
            built = aoti_compile_and_package(program, package_path=str(Path(scratch) / path.name),
                                             inductor_configs=configs)
            os.replace(built, path)

    stacked = with_stack_allocation(options)
    try:
        write(stacked)
    except Exception:  # noqa: BLE001  (the stack leans on inductor's internals)
        if stacked == options:
            raise
        write(options)


def build(graph, args: tuple, options: dict, path: Path) -> None:
    """Export ``graph(*args)`` and write its AOTInductor package to ``path``."""
    compile_program(export(graph, args), options, path)


def package_path(sample, args: tuple, sample_args: tuple, options: dict,
                 key=None) -> Path | None:
    """Where the package of :func:`packaged`'s arguments is stored; None: packages are off."""
    root = cache_dir()
    if root is None:
        return None
    shapes = [(tuple(a.shape), a.dtype, a.device.type) for a in _flat(args)]
    return root / (fingerprint(sample, sample_args, {**options, **(key or {}), "inputs": shapes})
                   + SUFFIX)


#: what :func:`packaged` returns for a package that a background process is building
PENDING = "pending"


def _lock(path: Path) -> Path:
    return path.with_suffix(".lock")


def _failed(path: Path) -> Path:
    return path.with_suffix(".failed")


def can_build_later() -> bool:
    """Whether builds can go on in a background process here: on Linux, unless turned off.

    ``TORCHADP_BUILD_LATER=0`` turns them off (a build is then made where it
    is needed, as with ``compile=True``): for a process whose other threads
    make ``fork`` unsafe, such as a Ray worker's (its gRPC threads).
    """
    return (sys.platform.startswith("linux") and hasattr(os, "fork")
            and os.environ.get("TORCHADP_BUILD_LATER", "1") != "0")


#: how many :func:`deferred` blocks are open, and the builds asked for in them (path ->
#: what builds it), started at the end of the outermost
_deferred = {"depth": 0, "waiting": {}}


@contextlib.contextmanager
def deferred():
    """Queued background builds asked for inside start when the outermost of these blocks ends.

    A build beside a run slows it (the paper's eager run, 20 s simulated:
    6.4 s alone, 14 to 19 s beside its packages' build, on this project's
    2-core machine, each process at a full core): the online loop's
    :meth:`~torchadp.OnlineLoop.run` is one such block, and a command may
    hold its builds until its own end by opening one around its work. Until
    it starts, this process holds the package's lock (a process that ends
    without it, killed, leaves a lock that the next one takes over).
    """
    _deferred["depth"] += 1
    try:
        yield
    finally:
        _deferred["depth"] -= 1
        if _deferred["depth"] == 0:
            for path in list(_deferred["waiting"]):
                start_now(path)


def start_now(path: Path) -> bool:
    """Start the deferred build of ``path`` now, its block still open; False: none waits."""
    waiting = _deferred["waiting"].pop(path, None)
    if waiting is not None:
        _fork(*waiting, path, queued=True)
    return waiting is not None


def build_later(graph, args: tuple, options: dict, path: Path, queued: bool = True) -> bool:
    """Start building the package of ``graph(*args)`` at ``path`` in a background process.

    The process is a fork of this one, so it exports the graph from the
    objects as they are (the key was taken from them), and it is detached: it
    goes on after this process ends, and the next process to need the
    package finds it. It holds ``path``'s lock file (``.lock``, its process
    id) while it builds, so no second build of the package starts meanwhile.
    ``queued`` builds are for a process that goes on without them: asked for
    in a :func:`deferred` block they start at its end, and they run one at a
    time, at a lower priority; the others (:func:`prepare`'s, which the
    process waits for) start at once. A build that fails leaves its error in
    ``.failed`` beside the package and is not tried in the background again
    (a later change of the sources is a new key). False where no build was
    started and none is under way: builds cannot go on in the background
    here (:func:`can_build_later`) or the build failed before.
    """
    if not can_build_later() or _failed(path).exists():
        return False
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.exists() or not locks.claim(_lock(path)):
        return True  # built meanwhile, or under way in another process
    if queued and _deferred["depth"]:
        _deferred["waiting"][path] = (graph, args, options)
    else:
        _fork(graph, args, options, path, queued)
    return True


def _fork(graph, args: tuple, options: dict, path: Path, queued: bool) -> None:
    """:func:`_build_detached` in a detached process (a session of its own, reaped at once)."""
    child = os.fork()
    if child:
        os.waitpid(child, 0)  # it forks the builder and ends at once: nothing left to reap
        return
    try:  # Ctrl-C in the terminal does not reach a session of its own
        os.setsid()
        if os.fork() == 0:
            _build_detached(graph, args, options, path, queued)
    finally:
        os._exit(0)


def _build_detached(graph, args: tuple, options: dict, path: Path, queued: bool) -> None:
    """The background process of :func:`build_later`: the build, alone, then its exit."""
    import fcntl
    import traceback

    lock = _lock(path)
    try:  # whatever fails here, the build included, is written down
        lock.write_text(str(os.getpid()))
        # no pipe or socket of the process it was forked from stays open here (a reader of one
        # would wait for this build to end), and what it prints goes to /dev/null
        null = os.open(os.devnull, os.O_RDWR)
        for fd in os.listdir("/proc/self/fd"):
            try:
                kind = os.readlink(f"/proc/self/fd/{fd}")
            except OSError:
                continue
            if int(fd) <= 2 or kind.startswith(("pipe:", "socket:")):
                os.dup2(null, int(fd))
        torch.set_num_threads(1)
        if queued:
            os.nice(10)
            slot = open(path.parent / "build-queue", "a")
            fcntl.flock(slot, fcntl.LOCK_EX)  # one queued build at a time on this cache
        if not path.exists():
            build(graph, args, {**options, "compile_threads": 1}, path)
    except BaseException:  # noqa: BLE001  (whatever it was, it is written down)
        _failed(path).write_text(traceback.format_exc())
    finally:
        lock.unlink(missing_ok=True)


def prepare(graph, sample, args: tuple, sample_args: tuple, options: dict,
            key=None, queued: bool = False) -> Path | None:
    """Start building the package a later :func:`packaged` (same arguments) will load.

    The build goes on in a background process (:func:`build_later`) while
    this process goes on; ``packaged(..., wait=True)`` waits for it. A first
    run that needs two packages so builds them side by side (``queued``:
    one after the other, at a lower priority, for a run that goes on without
    them). Nothing is done where packages are off, the package is stored or
    on its way, or builds cannot go on in the background here. Returns the
    package's path (None where packages are off), which :func:`packaged`
    takes as ``path``.
    """
    path = package_path(sample, args, sample_args, options, key)
    if path is not None and not path.exists():
        build_later(graph, args, options, path, queued)
    return path


def wait_for_builds(timeout: float | None = None) -> int:
    """Wait for the background builds under way in the cache; returns how many there were.

    Those this process holds back (:func:`deferred`) start now.
    """
    for path in list(_deferred["waiting"]):
        start_now(path)
    root = cache_dir()
    held = [] if root is None else [lock for lock in root.glob("*.lock") if locks.held(lock)]
    for lock in held:
        locks.wait(lock, timeout=timeout)
    return len(held)


def packaged(graph, sample, args: tuple, sample_args: tuple, options: dict, key=None,
             runners: int = 1, path: Path | None = None, wait: bool = True):
    """``(run, path)``: ``graph`` built into a package (or found built) and loaded; or None.

    The key is :func:`fingerprint` of ``sample(*sample_args)`` (a part of the graph's work: one
    sample, one step) with the inductor ``options`` (:data:`BATCH_LAST` among them, where given),
    what else ``key`` (a dict) names, and the shapes of ``args``, the graph's inputs. On CPU
    inductor's temporaries go on the stack where it can (:mod:`torchadp.compile.inductor`; built
    without if that fails). None where packages are off (:func:`cache_dir`) or the graph cannot
    be exported or built (with a warning): the caller compiles or runs it otherwise. ``path``:
    what :func:`prepare` returned for the same arguments (the key is not taken again: a
    fingerprint runs the sample once, eagerly).

    ``wait=False``: a package not stored is built in the background (:func:`build_later`) and
    :data:`PENDING` returned at once, the caller running without it meanwhile and asking again
    later; None where its background build failed before. ``wait=True`` waits for a build
    under way, else builds here.
    """
    if path is None:
        path = package_path(sample, args, sample_args, options, key)
    if path is None:
        return None
    if not path.exists() and not wait:
        if locks.held(_lock(path)) or build_later(graph, args, options, path):
            return PENDING
        if _failed(path).exists():
            return None
    start_now(path)  # a build this process holds back would never end the wait below
    locks.wait(_lock(path), path.exists)  # a build under way (prepared, or in the background)
    if not path.exists():
        try:
            build(graph, args, options, path)
        except Exception as err:  # noqa: BLE001  (anything export or inductor may raise)
            warnings.warn(f"could not package a graph ahead of time ({type(err).__name__}: "
                          f"{str(err).splitlines()[0][:200] if str(err) else ''}); "
                          f"it is compiled or run in this process instead", RuntimeWarning,
                          stacklevel=3)
            return None
        _failed(path).unlink(missing_ok=True)
    return load(path, runners), path


def load(path: Path, runners: int = 1):
    """``run(*inputs) -> tuple`` of the package at ``path``, without importing inductor.

    ``runners``: how many threads may call it at once. The outputs are the
    caller's: a model library hands out the same output buffers at every
    call, so they are copied (found when a BFGS kept an earlier call's
    value: it had changed under it). The package's model
    library is called through its C interface by :mod:`ctypes`, which
    releases the GIL, so tiles of a batch run in parallel threads (torch's
    loader, ``AOTIModelPackageLoader``, holds the GIL while it runs); a
    package that needs torch's proxy executor (an operator without a C shim)
    goes through that loader.
    """
    library = _library(path)
    if library is None:
        loader = torch._C._aoti.AOTIModelPackageLoader(str(path), "model", False, runners, -1)
        return lambda *inputs: tuple(t.clone() for t in loader.run(_flat(inputs)))
    return _CModel(library, runners)


def _flat(inputs):
    return [a for arg in inputs for a in (arg if isinstance(arg, tuple) else (arg,))]


def _library(path: Path) -> Path | None:
    """The model library of the package at ``path``, unpacked beside it; None: use the loader."""
    import zipfile

    target = path.with_suffix(".so")
    if target.exists():
        return target
    with zipfile.ZipFile(path) as package:
        names = package.namelist()
        libraries = [n for n in names if n.endswith(".so")]
        # the proxy executor's serialised operators: only torch's loader runs those
        extern = [n for n in names if n.endswith(".json") and not n.endswith("_metadata.json")]
        if len(libraries) != 1 or extern:
            return None
        with tempfile.NamedTemporaryFile(dir=path.parent, delete=False) as out:
            out.write(package.read(libraries[0]))
    os.replace(out.name, target)
    return target


@functools.cache
def _shim():
    """torch's C shim for AOTInductor (``aoti_torch/c/shim.h``): the calls made here, typed."""
    import ctypes
    from types import SimpleNamespace

    shim = ctypes.PyDLL(str(Path(torch.__file__).parent / "lib" / "libtorch_cpu.so"))
    handle, size = ctypes.c_void_p, ctypes.POINTER(ctypes.c_int64)
    calls = {"new": ("aoti_torch_new_tensor_handle", [handle, handle]),
             "copy": ("aoti_torch_copy_", [handle, handle, ctypes.c_int32]),
             "delete": ("aoti_torch_delete_tensor_object", [handle]),
             "dim": ("aoti_torch_get_dim", [handle, size]),
             "sizes": ("aoti_torch_get_sizes", [handle, ctypes.POINTER(size)]),
             "dtype": ("aoti_torch_get_dtype", [handle, ctypes.POINTER(ctypes.c_int32)])}
    out = {}
    for name, (symbol, args) in calls.items():
        out[name] = f = getattr(shim, symbol)
        f.argtypes, f.restype = args, ctypes.c_int32
    dtypes = {}
    for name, dtype in (("float64", torch.float64), ("float32", torch.float32),
                        ("float16", torch.float16), ("bfloat16", torch.bfloat16),
                        ("int64", torch.int64), ("int32", torch.int32), ("int16", torch.int16),
                        ("int8", torch.int8), ("uint8", torch.uint8), ("bool", torch.bool)):
        code = getattr(shim, f"aoti_torch_dtype_{name}")
        code.restype = ctypes.c_int32
        dtypes[code()] = dtype
    return SimpleNamespace(**out, dtypes=dtypes)


class _CModel:
    """An AOTInductor model library run through its C interface (``aoti_runtime/interface.h``).

    Its outputs are copied into new tensors by torch's C shim, and the
    model's own released there, never made Python objects: a model with
    small outputs keeps them in a cache of the calling thread, and such a
    tensor with a Python object needs the GIL when the thread's cache is freed
    at its end. A thread that ended while Python shut down (a
    ``ThreadPoolExecutor``'s) then aborted the process (``terminate called
    without an active exception``, 2 in 5 such processes).
    """

    def __init__(self, library: Path, runners: int):
        import ctypes

        self.ctypes, self.lib = ctypes, ctypes.CDLL(str(library))
        self.handle = ctypes.c_void_p()
        self._check(self.lib.AOTInductorModelContainerCreateWithDevice(
            ctypes.byref(self.handle), ctypes.c_size_t(runners), b"cpu", None), "create")
        count = ctypes.c_size_t()
        self._check(self.lib.AOTInductorModelContainerGetNumOutputs(self.handle,
                                                                    ctypes.byref(count)), "ask")
        self.outputs = count.value
        run = self.lib.AOTInductorModelContainerRun
        run.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_size_t, ctypes.c_void_p,
                        ctypes.c_size_t, ctypes.c_void_p, ctypes.c_void_p]
        self._run, self._arrays = run, {}  # the ctypes array types by length, made once
        self._made = None  # the outputs' (shape, dtype), read at the first call
        api = ctypes.pythonapi
        self.pointer = api.PyCapsule_GetPointer
        self.pointer.restype, self.pointer.argtypes = ctypes.c_void_p, [ctypes.py_object,
                                                                        ctypes.c_char_p]
        weakref.finalize(self, self.lib.AOTInductorModelContainerDelete, self.handle)

    @staticmethod
    def _check(code, what):
        if code != 0:
            raise RuntimeError(f"AOTInductor model library: {what} failed (error {code})")

    def _array(self, length):
        if length not in self._arrays:
            self._arrays[length] = self.ctypes.c_void_p * length
        return self._arrays[length]

    def handles(self, tensors) -> list:
        """New tensor handles (``AtenTensorHandle``) of ``tensors``, the caller's to free."""
        return [self.pointer(c, None) for c in
                torch._C._aoti.unsafe_alloc_void_ptrs_from_tensors(list(tensors))]

    def _shape(self, handle) -> tuple:
        ctypes, shim = self.ctypes, _shim()
        dim, sizes, dtype = ctypes.c_int64(), ctypes.POINTER(ctypes.c_int64)(), ctypes.c_int32()
        for code in (shim.dim(handle, ctypes.byref(dim)), shim.sizes(handle, ctypes.byref(sizes)),
                     shim.dtype(handle, ctypes.byref(dtype))):
            self._check(code, "ask an output")
        return tuple(sizes[i] for i in range(dim.value)), shim.dtypes[dtype.value]

    def __call__(self, *inputs):
        # the model reads its inputs at the strides it was built for: contiguous ones
        handles = self.handles([a.contiguous() for a in _flat(inputs)])
        outputs = self._array(self.outputs)()
        # the run takes the input handles and gives the caller the output handles
        code = self._run(self.handle, self._array(len(handles))(*handles), len(handles),
                         outputs, self.outputs, None, None)
        if code:
            self._check(code, "run")
        if self._made is None:
            self._made = [self._shape(h) for h in outputs]
        results = tuple(torch.empty(shape, dtype=dtype) for shape, dtype in self._made)
        shim = _shim()
        for target, out in zip(self.handles(results), outputs):
            shim.copy(target, out, 0)
            shim.delete(out)
            shim.delete(target)
        return results


class Bound:
    """A packaged model run on fixed input and output tensors, called without torch's Python.

    ``run()`` runs the model on the current values of ``inputs`` and copies
    its outputs into ``outputs`` (in place; the tensors must keep their
    storage), through ``ctypes`` calls into the model library and torch's C
    shim alone: a call of the sampled controller's small graph costs a few
    microseconds over the model's own time, where :class:`_CModel`'s
    tensors made and copied from Python cost as much again. None of the
    outputs may share memory with an input.
    """

    def __init__(self, model: "_CModel", inputs: list, outputs: list):
        import ctypes

        shim = _shim()
        self._new, self._copy, self._delete = shim.new, shim.copy, shim.delete
        self.model, self._tensors = model, list(inputs) + list(outputs)  # kept alive
        handles = model.handles(self._tensors)
        self._masters_in, self._masters_out = handles[:len(inputs)], handles[len(inputs):]
        size = ctypes.sizeof(ctypes.c_void_p)
        self._ins = (ctypes.c_void_p * len(inputs))()
        self._outs = (ctypes.c_void_p * len(outputs))()
        self._in_slots = [(m, ctypes.byref(self._ins, k * size))
                          for k, m in enumerate(self._masters_in)]
        self._counts = (len(inputs), len(outputs))
        weakref.finalize(self, _delete_all, self._delete, handles)

    def run(self) -> None:
        new, copy, delete, outs = self._new, self._copy, self._delete, self._outs
        for master, slot in self._in_slots:  # the run takes (and frees) its input handles
            new(master, slot)
        model = self.model
        code = model._run(model.handle, self._ins, self._counts[0], outs, self._counts[1], None,
                          None)
        if code:
            model._check(code, "run")
        for master, out in zip(self._masters_out, outs):
            copy(master, out, 0)
            delete(out)


def _delete_all(delete, handles):
    for handle in handles:
        delete(handle)
