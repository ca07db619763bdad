"""Packages' builds: AOTInductor's runtime interface compiled once, each build's own SIMD.

The split build itself runs in ``tests/test_aot.py``'s package test (the
package it builds matches eager and torch's own loader there).
"""

import subprocess
import sys

import pytest

from torchadp.compile import aoti_interface as interface

WRAPPER = """#include <a.h>
// Definition of AOTI runtime interface functions
#include <b.h>
extern "C" {
int AOTInductorModelContainerCreateWithDevice() { return 0; }
} // extern "C"
int model_part() { return 1; }
"""


def test_a_wrapper_splits_after_its_interface_with_the_includes_kept_for_the_rest():
    head, rest = interface.split(WRAPPER)
    end = WRAPPER.index(interface.END) + len(interface.END)
    assert head == WRAPPER[:end] + "\n"
    assert rest == "#include <a.h>\n#include <b.h>\n" + WRAPPER[end:]
    # not the shape expected: compiled whole
    assert interface.split(WRAPPER.replace('} // extern "C"', "}")) is None
    assert interface.split(WRAPPER.replace("CreateWithDevice", "Other")) is None
    assert interface.split(WRAPPER + WRAPPER) is None


def test_only_a_wrappers_compile_is_split(tmp_path):
    kernel = tmp_path / "x.kernel.cpp"
    kernel.write_text(WRAPPER)
    assert not interface._build_split(f"g++ {kernel} -c -o {tmp_path / 'x.o'}", tmp_path,
                                      tmp_path)
    wrapper = tmp_path / "x.wrapper.cpp"
    wrapper.write_text("int f() { return 0; }\n")
    assert not interface._build_split(f"g++ {wrapper} -c -o {tmp_path / 'x.o'}", tmp_path,
                                      tmp_path)
    assert not list(tmp_path.glob("*.o"))


def test_a_lock_is_held_by_one_process_and_taken_from_an_ended_one(tmp_path):
    import time

    from torchadp.utils import locks

    lock = tmp_path / "i.lock"
    assert locks.claim(lock) and lock.read_text().isdigit()
    assert not locks.claim(lock)  # held by this process, which runs
    ended = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                           capture_output=True, text=True, check=True)
    lock.write_text(ended.stdout.strip())
    assert not locks.held(lock)
    start = time.monotonic()
    locks.wait(lock, timeout=5.0)  # at once: its holder has ended
    assert time.monotonic() - start < 1.0
    assert locks.claim(lock)
    lock.write_text("")  # being written by its holder: held
    assert locks.held(lock)
    lock.unlink()
    assert not locks.held(lock)


@pytest.mark.compiled
def test_each_build_picks_its_simd_by_its_own_options():
    # inductor keeps the instruction sets it finds for the process, the AVX-512 ones whatever
    # cpp.vec_isa_ok was when first asked: each build finds them afresh by its own options
    import torch
    from torch._inductor import config, cpu_vec_isa

    from torchadp.compile.inductor import fresh_vec_isa

    def found(ok):
        with config.patch({"cpp.vec_isa_ok": ok}):
            fresh_vec_isa()
            return [str(isa) for isa in cpu_vec_isa.valid_vec_isa_list()]

    simd = found(True)
    assert found(False) == []  # a scalar build after a SIMD one: scalar
    assert found(True) == simd  # a SIMD build after a scalar one: the same SIMD as before
    if torch.backends.cpu.get_cpu_capability() != "DEFAULT":  # a CPU with SIMD
        assert simd
    fresh_vec_isa()
