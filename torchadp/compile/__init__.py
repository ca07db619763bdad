"""Compilation, and every private torch name torchadp uses: one door to torch's internals.

:mod:`.packages` builds a graph ahead of time into an AOTInductor package and
loads it without a trace (public as ``torchadp.aot``); :mod:`.aoti_interface`
compiles AOTInductor's runtime interface once for all packages;
:mod:`.inductor` puts a compiled chunk's temporaries on the C++ stack and its
runs last in memory; :mod:`.small` writes the products and solves of one
sample in the form each mode runs best; :mod:`.internals` wraps the private
names the rest of torchadp calls. No module outside this package names a
private torch API (``tests/test_layout.py`` holds it so).

Each private use, and the supported alternative:

============================================  =========================  =============================================
what (where)                                  supported alternative      why not, or when it is taken
============================================  =========================  =============================================
``torch._foreach_copy_``                      a loop of ``copy_``        one call for the 16 copies of an eager sample
(:func:`.internals.copy_all_`)                                           (30 us of its 300)
``torch._higher_order_ops.scan``              none in torch 2.13         a Python loop unrolls into a graph of every
(:func:`.internals.scan`)                                                step; ``scan`` is torch's prototype for it
``prims.inductor_force_stride_order``         none                       ``contiguous()`` is a no-op in a graph; this
(:func:`.internals.force_stride_order`)                                  is inductor's own layout constraint
``torch._inductor.aoti_compile_and_package``  itself: AOTInductor's      the documented entry point; it lives under
(:mod:`.packages`)                            documented entry point     ``torch._inductor``
``torch._C._aoti.AOTIModelPackageLoader``     ``torch._inductor.         the supported loader imports inductor
(:func:`.packages.load`)                      aoti_load_package``        (1.7 s of a process): taken only where the
                                                                         C++ loader is missing
the model library's C interface and torch's   the loader's ``run``       the loader holds the GIL while it runs (the
C shim by ``ctypes``, with                                               tiles of a batch run in threads) and makes
``torch._C._aoti.unsafe_alloc_void_ptrs_``                               Python tensors a call (a 1 kHz controller's
``from_tensors`` (:mod:`.packages`)                                      budget); the loader is the fall-back
``torch._inductor`` codegen classes: a CPU    ``aot_inductor.allow_      AOTInductor's own stack allocation does not
C++ wrapper with stack-allocated temporaries  stack_allocation`` alone   compile a ``scan`` whose carry is on the
(:mod:`.inductor`), the small ones only                                  stack, and puts all of a graph's temporaries
beside large ones on the heap                                            there or none; without it a sample of the
                                                                         paper's chunk took 35 us, with it 1.7; the
                                                                         264-feature chunk's 90 small temporaries
                                                                         (and 4 of 0.5-1.2 MB) went to ``malloc``,
                                                                         30% of its time
``torch._inductor.ir`` layouts (runs last,    none                       inductor chooses layouts itself; a chunk of
:func:`.inductor.batch_last`)                                            1024 runs laid out runs last takes half the
                                                                         time
``torch._inductor.cpu_vec_isa`` caches        none                       a process's builds otherwise keep the SIMD
(:func:`.inductor.fresh_vec_isa`)                                        of its first build
``torch._inductor.cpp_builder``               none                       the runtime interface compiled once, not
(:mod:`.aoti_interface`)                                                 into every package (5 s of g++ a build)
============================================  =========================  =============================================

Each piece checks that the torch it runs on has what it needs and otherwise
steps aside: packages off (:func:`.packages.set_cache_dir` ``(None)``), the
loop compiles with ``torch.compile`` alone, and the stack allocation and the
layouts are left out. The test suite runs on the plain path, packages off
(``TORCHADP_CACHE_DIR`` empty), but for the tests marked ``packages``
(``tests/conftest.py``), which test the packages themselves.

The compiled paths (the loop's chunks, the packages, the compiled sampled
controller) are tested on torch 2.13 and 2.14; on an older torch
:func:`supported` is False: ``compile='auto'`` then runs eagerly and
``compile=True`` says so (torch 2.4.1, the oldest the package takes, runs
the eager paths with the same results, but not the loop's ``scan`` as it is
built here, nor inductor's options as they are given).
"""

import torch as _torch

#: the oldest torch the compiled paths are tested on (``benchmarks/torch_versions.py``)
OLDEST_TORCH = (2, 13)


def supported() -> bool:
    """Whether this torch is one the compiled paths are tested on (:data:`OLDEST_TORCH` on)."""
    return _torch.__version__ >= OLDEST_TORCH


def check_supported(what: str) -> None:
    """Raise ``ValueError`` naming ``what`` where this torch is older than the compiled paths'."""
    if not supported():
        raise ValueError(f"{what} needs torch {'.'.join(map(str, OLDEST_TORCH))} or newer "
                         f"(this is {_torch.__version__}); compile=False runs eagerly")
