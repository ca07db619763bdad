"""A compiled chunk's small temporaries on the C++ stack, and its runs last in memory.

In a chunk compiled by inductor with its C++ wrapper, every intermediate
tensor of the loop body is a heap tensor made and freed at each sample. At one
run that is most of the cost: in the paper's example 30 of 35 us a sample went
to ``malloc`` and ``free`` (measured with ``perf``), 1 us to the arithmetic.
Inductor can allocate small temporaries as arrays on the stack
(``aot_inductor.allow_stack_allocation``, the "array-ref" C++ wrapper), a path
built for AOTInductor. Two things keep it from a ``scan`` compiled
just in time: the CPU C++ wrapper is chosen once per process, when inductor
registers its backends, and the loop's code hands a stack array on as the next
carry, which does not compile. :func:`stack_allocation_options` registers a CPU
C++ wrapper that takes the array-ref path when that option is set and copies a
stack-allocated carry to the heap, and returns the option; every other compile
keeps torch's own wrapper. Where this torch lacks the pieces it returns ``{}``
and the chunk compiles as before.

:func:`batch_last` lays a build's temporaries out with the runs contiguous
(for a chunk of many runs), so that its loops run over the runs innermost.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import math

OPTION = "aot_inductor.allow_stack_allocation"
#: inductor's option whose value keys its graph cache by what this module changes
MARKED = "unsafe_marked_cacheable_functions"
#: the most bytes of temporaries a build puts on the stack (inductor's own limit is 100k
#: numbers of any size). The sampled controller's sample at 128 features in float64 holds
#: 0.85 MB: on the heap its 68 tensors took 30 of its 63 us a call in malloc and free (perf),
#: on the stack the call took 34 us. A thread that runs such a build needs this much stack
#: beyond its own (Linux gives a thread 8 MiB unless told otherwise)
STACK_BYTES = 2 << 20
#: a temporary larger than this stays on the heap, the others go on the stack. A sample of
#: the generic-scaling table's 264-feature chunk holds four temporaries of 0.55 to 1.2 MB
#: (the filters, the least-squares inverse) and some ninety of a few numbers: all on the
#: heap, malloc and free took 30% of its time (perf)
STACK_BUFFER_BYTES = 64 << 10


def fresh_vec_isa() -> None:
    """Let the next build pick its SIMD by its own ``cpp.vec_isa_ok``.

    Inductor keeps the SIMD instruction sets it found for the whole process
    (``cpu_vec_isa.valid_vec_isa_list`` is cached), and finds none while
    ``cpp.vec_isa_ok`` is False: after one scalar build every later build of
    the process was scalar too (the policy improvement's SIMD package built
    after a scalar one ran 2.63 ms a call, as the scalar one, against 1.47 ms).
    The AVX-512 sets also keep their own answer (their ``__bool__`` is cached
    without ``vec_isa_ok``, torch 2.13): the first False stayed, and a later
    SIMD build took AVX2 (the paper's chunk at 1024 runs built after its
    one-run chunk in one process: 6.45 against 5.60 to 6.07 s).
    """
    try:
        from torch._inductor import cpu_vec_isa
    except ImportError:
        return
    cached = [cpu_vec_isa.valid_vec_isa_list] + [
        klass.__dict__["__bool__"] for klass in vars(cpu_vec_isa).values()
        if isinstance(klass, type) and "__bool__" in klass.__dict__]
    for function in cached:
        clear = getattr(function, "cache_clear", None)
        if clear is not None:
            clear()


@contextlib.contextmanager
def batch_last(runs: int):
    """While open, inductor lays out a buffer of ``runs`` rows with its rows contiguous.

    Inductor gives each temporary it is free to lay out (``FlexibleLayout``)
    the strides of its reads, else row-major ones: a chunk's ``(B, p, q)``
    temporaries (the runs first, as the step writes them) so hold a run's
    ``p q`` numbers side by side, and each kernel loops over the runs
    outermost, its inner loops 1 to 5 numbers long, in scalar C++. Laid out
    with the runs fastest (``(p, q, B)`` in memory), every kernel that reads
    and writes them loops over the runs innermost, and its C++ runs in SIMD
    over them (the paper's chunk at 1024 runs: about half the time, see
    :data:`torchadp.runtime.step.BATCH_LAST_RUNS`). Values are the same; only where
    they lie changes. ``runs == 0``, or a torch without these pieces: nothing
    changes.
    """
    try:
        from torch._inductor import ir
    except ImportError:
        ir = None
    buffer = getattr(ir, "ComputedBuffer", None)
    if not runs or not all(hasattr(buffer, name) for name in (
            "decide_layout", "freeze_layout_with_fill_order", "get_size")) or not hasattr(
            ir, "FlexibleLayout"):
        yield
        return
    original = buffer.decide_layout

    def decide_layout(self):
        if isinstance(self.layout, ir.FlexibleLayout):
            shape = self.get_size()
            if len(shape) >= 2 and shape[0] == runs:  # fill order: the runs, then the rest
                self.freeze_layout_with_fill_order([0, *range(len(shape) - 1, 0, -1)])
                return
        original(self)

    buffer.decide_layout = decide_layout
    try:
        yield
    finally:
        buffer.decide_layout = original


@functools.cache
def stack_allocation_options() -> dict:
    """Inductor options for a chunk with stack-allocated temporaries, or ``{}`` if unsupported."""
    try:
        import torch
        from torch._inductor import config, ir
        from torch._inductor.codegen import common
        from torch._inductor.codegen.cpp_utils import DTYPE_TO_CPP
        from torch._inductor.codegen.cpp_wrapper_cpu_array_ref import CppWrapperCpuArrayRef
        from torch._inductor.codegen.wrapper import AllocateLine, PythonWrapperCodegen
    except ImportError:
        return {}
    if not (hasattr(config.aot_inductor, "allow_stack_allocation")
            and hasattr(common, "device_codegens") and hasattr(ir, "ShapeAsConstantBuffer")
            and all(hasattr(CppWrapperCpuArrayRef, name) for name in (
                "codegen_subgraph_prefix", "codegen_subgraph_suffix", "codegen_tensor_item",
                "codegen_while_loop", "memory_plan_reuse",
                "static_shape_for_buffer_or_none"))):
        return {}

    class StackCarryWrapper(CppWrapperCpuArrayRef):
        """The array-ref wrapper, with a loop's stack-allocated carry copied to the heap.

        And less of AOTInductor's bookkeeping at each iteration of a loop: its
        index and condition read from their data, not through the shim's
        ``item`` (torch's dispatcher) after a heap copy of the condition, and
        no tensor handle for an input a subgraph does not read. A packaged
        sample of the paper's chunk took 2.5 us before these, 1.7 us now.
        """

        def __init__(self):
            super().__init__()
            self.conditions = set()  # the loops' conditions (<loop>_cond_result), read as bools

        @staticmethod
        def create(*args, **kwargs):
            return StackCarryWrapper()

        def _stack_bytes(self, buffer):
            """The bytes ``buffer`` takes on the stack; None: it stays on the heap (a
            dynamic shape, or more than :data:`STACK_BUFFER_BYTES`)."""
            shape = self.static_shape_for_buffer_or_none(buffer)
            size = None if shape is None else math.prod(shape) * buffer.get_dtype().itemsize
            return size if size is not None and size <= STACK_BUFFER_BYTES else None

        def can_stack_allocate_buffer(self, buffer):
            return (super().can_stack_allocate_buffer(buffer)
                    and self._stack_bytes(buffer) is not None)

        def memory_plan_reuse(self):
            # the array-ref wrapper's own planning keeps one peak estimate across the loop's
            # subgraphs and fails on some bodies (an index out of range at two threads):
            # plan as torch's other wrappers do, then size the stack as it does, of the
            # buffers that go there
            PythonWrapperCodegen.memory_plan_reuse(self)
            total = sum(self._stack_bytes(line.node) or 0 for line in self.lines
                        if isinstance(line, AllocateLine) and line.node.get_device().type == "cpu")
            self.allow_stack_allocation = (self.allow_stack_allocation is not False
                                           and config.aot_inductor.allow_stack_allocation
                                           and total <= STACK_BYTES)

        def codegen_subgraph_prefix(self, subgraph, outer_inputs, outer_outputs):
            # a handle (a heap tensor) for each input the subgraph reads, not for all: a
            # loop's condition reads its index alone, not the state and the inputs
            read = {subgraph.graph.qualify_name(node.target)
                    for node in subgraph.graph_module.graph.nodes
                    if node.op == "placeholder" and node.users}
            for (inner, value), outer in zip(subgraph.graph.graph_inputs.items(), outer_inputs):
                if not isinstance(value, ir.TensorBox) or inner not in read:
                    continue
                self.writeline(f"AtenTensorHandle {inner}_handle;")
                self.writeline(
                    "[&](auto&& _t) { if constexpr "
                    "(::torch::aot_inductor::is_arrayref_tensor_type_v"
                    "<std::decay_t<decltype(_t)>>) { AOTI_TORCH_ERROR_CODE_CHECK("
                    f"aoti_torch_assign_tensors_out(borrow_arrayref_tensor_as_tensor(_t), &{inner}"
                    "_handle)); } else { AOTI_TORCH_ERROR_CODE_CHECK(aoti_torch_assign_tensors_out("
                    f"_t, &{inner}_handle)); }} }}({outer});")
                self.writeline(f"RAIIAtenTensorHandle {inner}({inner}_handle);")

        def codegen_while_loop(self, while_loop, stack_output=False):
            self.conditions.add(f"{while_loop.get_name()}_cond_result")
            super().codegen_while_loop(while_loop, stack_output)

        def codegen_tensor_item(self, dtype, tensor, scalar, indented_buffer=None):
            writer = indented_buffer or self
            if tensor in self.conditions:  # read where the condition's subgraph wrote it
                writer.writeline(f"bool {scalar} = {tensor}_read;")
                return
            if dtype in (torch.float16, torch.bfloat16):
                super().codegen_tensor_item(dtype, tensor, scalar, indented_buffer)
                return
            ctype = DTYPE_TO_CPP[dtype]
            writer.writeline(f"{ctype} {scalar} = *static_cast<const {ctype}*>("
                             f"static_cast<const void*>(get_data_ptr_wrapper({tensor})));")

        def codegen_subgraph_suffix(self, subgraph, outer_inputs, outer_outputs):
            # which buffers go on the stack is settled after this line is written,
            # so the C++ picks the copy or the move by the buffer's type
            for inner, outer in zip(subgraph.graph.graph_outputs, outer_outputs):
                src = inner.codegen_reference()
                if isinstance(inner, ir.ShapeAsConstantBuffer):
                    self.writeline(f"{outer} = {src};")
                    continue
                if outer in self.conditions:  # a bool, read before the loop body runs
                    self.writeline(f"bool {outer}_read = *static_cast<const bool*>("
                                   f"static_cast<const void*>(get_data_ptr_wrapper({src})));")
                    continue
                self.writeline(f"{outer}.reset();")
                self.writeline(
                    "[&](auto&& t) { if constexpr (::torch::aot_inductor::is_arrayref_tensor_type_v"
                    f"<std::decay_t<decltype(t)>>) {{ {outer} = t.expensiveCopyToTensor(); }} "
                    f"else {{ {outer} = std::move(t); }} }}({src});")

    class CpuWrapper:
        """Torch's CPU C++ wrapper, or the one above when the option is set."""

        def __init__(self, default):
            self.default = default

        def create(self, *args, **kwargs):
            cls = StackCarryWrapper if config.aot_inductor.allow_stack_allocation else self.default
            return cls.create(*args, **kwargs)

        def __getattr__(self, name):  # class attributes inductor reads (supports_caching)
            return getattr(self.default, name)

    common.init_backend_registration()
    entry = common.device_codegens.get("cpu")
    if entry is None or entry.cpp_wrapper_codegen is None:
        return {}
    common.device_codegens["cpu"] = dataclasses.replace(
        entry, cpp_wrapper_codegen=CpuWrapper(entry.cpp_wrapper_codegen))
    # (a name no graph calls: it only keys inductor's cache by the stack's budget)
    return {OPTION: True, MARKED: {"torchadp.stack_bytes": f"{STACK_BYTES}/{STACK_BUFFER_BYTES}"}}


def with_stack_allocation(options: dict) -> dict:
    """``options`` with :func:`stack_allocation_options` (their cache keys merged)."""
    stack = stack_allocation_options()
    return {**options, **stack, **({MARKED: {**options.get(MARKED, {}), **stack[MARKED]}}
                                   if MARKED in stack else {})}
