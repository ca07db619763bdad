"""Chunks packaged ahead of time (torchadp.aot): the key, the package against eager, the load.

One package is built here (about 15 s): the compiled tests' setting, the
paper's experiment at B = 1 with chunks of 400 samples.
"""

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from experiments import na2014 as experiment
from torchadp import aot
from torchadp.runtime.step import CompiledChunk
from torchadp import compile as compiling

#: the compiled paths are tested on their torch versions only (torchadp.compile.supported)
pytestmark = pytest.mark.skipif(not compiling.supported(),
                                reason="a torch older than the compiled paths'")

CHUNK = 400
ROOT = Path(__file__).resolve().parents[1]


def _settings(**changes):
    return {**experiment.DEFAULTS, "scenario": "noise-free", "noise": 0.0, "critic": "law",
            "T": 0.8, **changes}


def test_the_key_sees_constants_literals_and_shapes_but_not_input_values():
    A = torch.tensor([[0.0, 1.0], [-1.0, 0.0]])

    def body(x, xs):
        return (x @ A.T.to(x.dtype)).mul(0.5) + xs[0]

    x, xs = torch.ones(3, 2), (torch.zeros(3, 2),)
    key = aot.fingerprint(body, (x, xs), {})
    assert aot.fingerprint(body, (2 * x, (xs[0] + 1,)), {}) == key  # inputs: by shape only
    assert aot.fingerprint(body, (x, xs), {"stride": 2}) != key
    assert aot.fingerprint(body, (torch.ones(4, 2), (torch.zeros(4, 2),)), {}) != key
    assert aot.fingerprint(body, (x.float(), (xs[0].float(),)), {}) != key
    A[1, 0] = -2.0  # a constant the body reads, changed in place
    assert aot.fingerprint(body, (x, xs), {}) != key
    A[1, 0] = -1.0

    def other(x, xs):  # the same, with another literal
        return (x @ A.T.to(x.dtype)).mul(0.25) + xs[0]
    assert aot.fingerprint(other, (x, xs), {}) != key

    def swapped(x, xs):  # the same calls, on the inputs the other way round
        return (xs[0] @ A.T.to(x.dtype)).mul(0.5) + x
    assert aot.fingerprint(swapped, (x, xs), {}) != key
    assert aot.fingerprint(body, (x, (x,)), {}) != key  # one tensor as both inputs
    assert aot.fingerprint(body, (x, xs), {}) == key


def test_a_loop_bodys_small_constants_are_written_into_it_and_large_ones_stay_inputs():
    from torch._higher_order_ops.scan import scan

    small = torch.tensor([[0.5, -1.0], [2.0, 0.25]])
    exponents = torch.tensor([1, 2])
    large = torch.linspace(0.0, 1.0, aot.INLINE_ENTRIES + 1)

    def graph(x, xs):
        def inner(c, v):
            return (c @ small + v * large.mean()).pow(exponents) * 0.1, c.new_zeros(0)

        def body(c, v):  # a scan in a scan, as in a chunk with a stride
            c, _ = scan(inner, c, v)
            return c, c + small.sum(0)

        return scan(body, x, xs)

    x, xs = torch.full((3, 2), 0.3), torch.rand(4, 5, 3, 2)
    program = aot.export(graph, (x, xs))
    outer = next(n for n in program.graph_module.graph.nodes if aot._is_scan(n))
    body = getattr(program.graph_module, outer.args[0].target)
    inner = next(n for n in body.graph.nodes if aot._is_scan(n))
    sizes = [[a.meta["val"].numel() for a in n.args[3]] for n in (outer, inner)]
    assert sizes == [[aot.INLINE_ENTRIES + 1]] * 2  # small and exponents: in the bodies' code
    expected = graph(x, xs)
    got = program.module()(x, xs)
    for a, b in zip(got, expected):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


@pytest.mark.parametrize("lead", [False, True], ids=["as-shaped", "lead_joins"])
def test_a_graph_with_lead_joins_builds_its_joins_rows_first_to_the_same_values(lead):
    from torch._higher_order_ops.scan import scan

    aten = torch.ops.aten

    def features(x):  # a basis's way: (R, n) -> (R, F), its Jacobian (R, F, n)
        c = torch.cos(2 * x[:, 0])
        jacobian = torch.stack([torch.stack([torch.zeros_like(c), torch.ones_like(c)], -1),
                                torch.cat([x[:, :1] * c[:, None], c[:, None]], 1)], -2)
        return torch.stack([x[:, 1], x[:, 1] * c], dim=-1), jacobian

    def graph(x, xs):
        def body(c, v):
            f, J = features(c.T)
            return c + 0.1 * (f.T + J.sum(-1).T) * v, c.new_zeros(0)

        return scan(body, x, xs)[0]

    if lead:
        graph.lead_joins = True
    x, xs = torch.rand(2, 37, dtype=torch.float64), torch.rand(5, 1, 37, dtype=torch.float64)
    program = aot.export(graph, (x, xs))
    scan_node = next(n for n in program.graph_module.graph.nodes if aot._is_scan(n))
    body = getattr(program.graph_module, scan_node.args[0].target)
    joins = [n for n in body.graph.nodes if n.target in (aten.stack.default, aten.cat.default)]
    assert len(joins) == 4
    # rows first: each join along dim 0, of its parts with their rows (dim 0) moved last
    assert all((n.args[1] == 0) == lead for n in joins)
    if lead:
        assert all(n.meta["val"].shape[-1] == 37 and n.meta["val"].is_contiguous()
                   for n in joins)
    torch.testing.assert_close(program.module()(x, xs), graph(x, xs), rtol=0, atol=0)


def test_small_matrix_products_become_a_multiply_and_a_sum_and_large_ones_stay():
    # an extern mm in a graph turns its stack allocation off: the plants' x @ A.T
    aten = torch.ops.aten
    torch.manual_seed(0)
    A = torch.randn(8, 8, dtype=torch.float64)

    def graph(x, batch, large):  # 64 and 4 * 2 * 4 * 4 multiply-adds; 4 * 64 * 64 * 32
        return x @ A.T, batch @ A[:4, :4], large.mT @ large

    args = (torch.randn(1, 8, dtype=torch.float64), torch.randn(4, 2, 4, dtype=torch.float64),
            torch.randn(4, 32, 64, dtype=torch.float64))
    program = aot.export(graph, args)
    nodes = list(program.graph_module.graph.nodes)
    assert [tuple(n.meta["val"].shape) for n in nodes if n.target in aot.PRODUCTS] == [
        (4, 64, 64)]
    assert sum(n.target is aten.sum.dim_IntList for n in nodes) == 2
    for got, expected in zip(program.module()(*args), graph(*args)):
        assert got.shape == expected.shape
        torch.testing.assert_close(got, expected, rtol=1e-15, atol=1e-14)


def test_batch_last_lays_buffers_of_that_many_rows_out_rows_fastest_while_open():
    from torch._inductor import ir

    from torchadp.compile.inductor import batch_last

    def buffer(size):
        return ir.ComputedBuffer(name="buf0", data=None, layout=ir.FlexibleLayout(
            torch.device("cpu"), torch.float64, size))

    torchs_own = ir.ComputedBuffer.decide_layout
    rows, fixed = buffer([8, 3, 2]), buffer([8, 3])
    fixed.layout = ir.FixedLayout(torch.device("cpu"), torch.float64, [8, 3], [3, 1])
    with batch_last(8):
        rows.decide_layout()
        fixed.decide_layout()
    # (8, 3, 2) lies as (3, 2, 8): the rows contiguous, the rest row-major above them
    assert list(rows.layout.stride) == [1, 16, 8] and isinstance(rows.layout, ir.FixedLayout)
    assert list(fixed.layout.stride) == [3, 1]  # a layout already fixed stays as it is
    assert ir.ComputedBuffer.decide_layout is torchs_own  # torch's own once closed
    with batch_last(0):
        assert ir.ComputedBuffer.decide_layout is torchs_own


def test_the_cache_directory_is_set_cleared_and_checked(tmp_path, monkeypatch):
    aot.set_cache_dir(tmp_path)
    assert aot.cache_dir() == tmp_path
    (tmp_path / "a.pt2").write_bytes(b"x")
    (tmp_path / "a.so").write_bytes(b"x")  # its unpacked model library
    (tmp_path / "aoti-interface-0.o").write_bytes(b"x")  # what the builds share
    (tmp_path / "notes.txt").write_text("kept")
    assert aot.clear_cache() == 1 and (tmp_path / "notes.txt").exists()
    assert not (tmp_path / "a.so").exists() and not (tmp_path / "aoti-interface-0.o").exists()
    assert aot.clear_cache() == 0
    with pytest.raises(ValueError, match="path"):
        aot.set_cache_dir(3)
    aot.set_cache_dir(None)
    assert aot.cache_dir() is None
    monkeypatch.setattr(aot, "_chosen", aot._UNSET)
    monkeypatch.setenv("TORCHADP_CACHE_DIR", str(tmp_path / "env"))
    assert aot.cache_dir() == tmp_path / "env"
    monkeypatch.setenv("TORCHADP_CACHE_DIR", "")
    assert aot.cache_dir() is None


_FRESH = """
import json, sys
import torch
from experiments import na2014 as experiment
from torchadp.utils import threads as _threads
settings = json.loads(sys.argv[1])
loop = experiment.build(settings, compile=True, chunk_steps={chunk})
run = loop.run()
chunk = loop._chunk
inputs = {{k: v for k, v in loop._chunk_inputs(1, {chunk}).items() if k != "active"}}
carried, groups = chunk._prepare(loop._live(), inputs)
args = chunk._args(chunk._layouts_of(carried, groups)[0], carried, groups)
# the model from the tiles' threads, there when Python shuts down
_threads.in_parallel([lambda: 0] + [lambda: chunk._compiled(*args)] * 4)
print(json.dumps({{"packaged": str(loop._chunk.packaged), "W_hat": run.W_hat[-1].tolist(),
                  "x": run.x[-1].tolist(), "first_step_s": run.extra["first_step_s"],
                  "dynamo": "torch._dynamo" in sys.modules,
                  "inductor": "torch._inductor" in sys.modules}}))
"""


def test_a_packaged_chunk_matches_eager_and_loads_in_a_fresh_process_without_dynamo(
        package_cache, monkeypatch):
    settings = _settings()
    eager = experiment.build(settings, compile=False).run()
    loop = experiment.build(settings, compile=True, chunk_steps=CHUNK)
    run = loop.run()
    path = loop._chunk.packaged
    assert path is not None and path.parent == package_cache and path.exists()
    # its wrapper was built as the interface (an object the builds share) and the rest
    assert len(list(package_cache.glob("aoti-interface-*.o"))) == 1
    for name in ("x", "u", "C_hat", "W_hat", "excitation_identifier", "excitation_critic"):
        torch.testing.assert_close(getattr(run, name), getattr(eager, name), rtol=0,
                                   atol=1e-10, msg=name)
    # the model library through its C interface (GIL released) = torch's loader
    chunk = loop._chunk
    inputs = {k: v for k, v in loop._chunk_inputs(1, CHUNK).items() if k != "active"}
    carried, groups = chunk._prepare(loop._live(), inputs)
    args = chunk._args(chunk._layouts_of(carried, groups)[0], carried, groups)
    assert type(chunk._compiled).__name__ == "_CModel"
    loader = torch._C._aoti.AOTIModelPackageLoader(str(path), "model", False, 1, -1)
    ours = chunk._compiled(*args)
    for mine, torchs in zip(ours, loader.run([args[0], *args[1]])):
        assert torch.equal(mine, torchs)
    # each call's outputs are its own: a later call with other inputs leaves them as they were
    kept = [t.clone() for t in ours]
    chunk._compiled(args[0] * 0.5, args[1])
    assert all(torch.equal(a, b) for a, b in zip(ours, kept))
    # a later process with the same loop loads it: the same numbers, and no trace; and it
    # ends cleanly with the model run from the tiles' threads (a model's small outputs are
    # cached by the thread: made Python objects, and that thread ending while Python shut
    # down, they aborted the process, 2 in 5 with threads of a ThreadPoolExecutor)
    env = {**os.environ, "TORCHADP_CACHE_DIR": str(package_cache), "OMP_NUM_THREADS": "1",
           "PYTHONPATH": str(ROOT)}
    out = subprocess.run([sys.executable, "-c", _FRESH.format(chunk=CHUNK),
                          json.dumps(settings)], env=env, cwd=ROOT, capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0 and "terminate" not in out.stderr, out.stderr
    fresh = json.loads(out.stdout.splitlines()[-1])
    assert fresh["packaged"] == str(path)
    assert not fresh["dynamo"] and not fresh["inductor"]
    assert fresh["W_hat"] == run.W_hat[-1].tolist() and fresh["x"] == run.x[-1].tolist()
    # another constant (the identifier's gain): another key, another package
    other = experiment.build({**settings, "gamma1": 2 * settings["gamma1"]}, compile=True,
                             chunk_steps=CHUNK)
    def fails(*args):
        raise RuntimeError("no build here")

    monkeypatch.setattr(aot, "build", fails)
    # compiled in the process instead: here the graph is run as it is (torch.compile's
    # trace of it is the compiled tests' and would cost a second cold compile)
    traced = []
    monkeypatch.setattr(CompiledChunk, "_jit", lambda self, graph: traced.append(graph) or graph)
    with pytest.warns(RuntimeWarning, match="could not package"):
        other.run()
    assert other._chunk.packaged is None and len(traced) == 1


def test_a_package_whose_stack_allocation_fails_is_built_without_it(package_cache,
                                                                     monkeypatch):
    from torch import _inductor

    from torchadp.compile.inductor import OPTION

    calls = []

    def compile_and_package(program, package_path, inductor_configs):
        calls.append(dict(inductor_configs))
        if OPTION in inductor_configs:
            raise RuntimeError("C++ compile error")
        Path(package_path).write_bytes(b"")
        return package_path

    monkeypatch.setattr(aot, "export", lambda graph, args: "program")
    monkeypatch.setattr(_inductor, "aoti_compile_and_package", compile_and_package)
    monkeypatch.setattr(aot, "load", lambda path, runners=1: "loaded")
    x = torch.ones(2)
    assert aot.packaged(None, torch.neg, (x,), (x,), {})[0] == "loaded"
    assert [OPTION in c for c in calls] == [True, False]


@pytest.mark.forks_a_build  # (see tests/conftest.py)
def test_a_package_built_in_the_background_after_its_block_is_found_by_the_next_call(
        package_cache):
    import time

    def graph(x):
        return (x * 2.0,)

    x = torch.ones(3)
    path = aot.package_path(graph, (x,), (x,), {})
    with aot.deferred():
        assert aot.packaged(graph, graph, (x,), (x,), {}, wait=False) is aot.PENDING
        # one build under way, its process waiting for the block's end
        assert aot.packaged(graph, graph, (x,), (x,), {}, wait=False) is aot.PENDING
        time.sleep(1.0)
        assert path.with_suffix(".lock").exists() and not path.exists()
    assert aot.wait_for_builds() == 1
    assert path.exists() and not list(package_cache.glob("*.lock"))
    run, found = aot.packaged(graph, graph, (x,), (x,), {}, wait=False)
    assert found == path and torch.equal(run(x)[0], x * 2.0)
    aot.set_cache_dir(None)
    assert aot.packaged(graph, graph, (x,), (x,), {}, wait=False) is None  # packages off


def test_background_builds_turned_off_start_no_process(package_cache, monkeypatch):
    monkeypatch.setenv("TORCHADP_BUILD_LATER", "0")
    x = torch.ones(3)
    path = aot.package_path(torch.neg, (x,), (x,), {})
    assert not aot.can_build_later()
    assert aot.build_later(torch.neg, (x,), {}, path) is False
    assert not list(package_cache.glob("*.lock"))


@pytest.mark.forks_a_build  # (see tests/conftest.py)
def test_a_background_build_that_fails_says_why_and_is_not_tried_again(package_cache):
    def graph(x):
        raise RuntimeError("this graph cannot be exported")

    x = torch.ones(3)
    assert aot.packaged(graph, torch.neg, (x,), (x,), {}, wait=False) is aot.PENDING
    aot.wait_for_builds()
    path = aot.package_path(torch.neg, (x,), (x,), {})
    # (once seen in a fresh clone's loaded suite: the lock gone before the record was readable;
    # the record is what this test is about, so it waits for it a while)
    failed = path.with_suffix(".failed")
    for _ in range(600):
        if failed.exists() and "cannot be exported" in failed.read_text():
            break
        time.sleep(0.1)
    assert "cannot be exported" in failed.read_text(), failed.read_text()
    assert aot.packaged(graph, torch.neg, (x,), (x,), {}, wait=False) is None
    with pytest.warns(RuntimeWarning, match="could not package"):  # asked to wait: tried here
        assert aot.packaged(graph, torch.neg, (x,), (x,), {}) is None
    assert aot.clear_cache() == 0 and not path.with_suffix(".failed").exists()
