"""AOTInductor's runtime interface compiled once, not into every package.

The C++ wrapper of an AOTInductor package begins with the model library's C
interface (``AOTInductorModelContainerCreateWithDevice`` and the rest,
torch's ``codegen/aoti_runtime/interface.cpp``): the same text for every
model of a torch version, and the larger part of compiling the wrapper. The
paper's two packages (torch 2.13, this project's 2-core VM): 9.9 s of ``g++``
for the wrapper, of which 5.3 s for the interface alone and 6.4 s for the
rest alone. :func:`shared` splits a package's wrapper there while
inductor builds it: the interface is compiled into an object kept in a
directory (keyed by its text and the compile command), the rest on its own,
and the two are joined into the object file inductor expects (``-r``, a
relocatable link). The build that makes the interface compiles the two halves
at once (two ``g++``); another build meanwhile compiles its rest and waits for
the interface. Where the wrapper does not have the expected shape, or
anything of this fails, the wrapper is compiled whole, as inductor would.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import hashlib
import os
import shlex
import subprocess
import tempfile
from pathlib import Path

from ..utils import locks

#: the line that ends the interface's definitions in the wrapper
END = '} // extern "C"'
#: a name only the interface defines
MARK = "AOTInductorModelContainerCreateWithDevice"
PREFIX = "aoti-interface-"
#: the longest a build waits for another process's interface before compiling its own, s
WAIT_S = 120.0


def split(source: str):
    """``(interface, rest)`` of a wrapper's text, the rest with the interface's includes; or None."""
    head, found, tail = source.partition(END)
    if not found or MARK not in head or MARK in tail:
        return None
    includes = [line for line in head.splitlines() if line.startswith("#include")]
    return head + found + "\n", "\n".join(includes) + "\n" + tail


def _compile(command: list, source: int, output: int, text: str, target: Path, cwd) -> None:
    """``command`` with its source (``source``) and output (``output``) tokens replaced."""
    with tempfile.TemporaryDirectory(dir=target.parent) as scratch:
        src = Path(scratch) / "part.cpp"
        src.write_text(text)
        out = Path(scratch) / "part.o"
        tokens = list(command)
        tokens[source], tokens[output] = str(src), str(out)
        subprocess.run(tokens, cwd=cwd, check=True, stdout=subprocess.DEVNULL,
                       stderr=subprocess.DEVNULL)
        os.replace(out, target)  # whole or not at all: a concurrent build may read it


def _build_split(command_line: str, cwd, directory: Path) -> bool:
    """Compile a wrapper as interface and rest; False where it is not a wrapper's compile."""
    tokens = shlex.split(command_line)
    sources = [i for i, t in enumerate(tokens) if t.endswith(".wrapper.cpp")]
    if len(sources) != 1 or "-c" not in tokens or "-o" not in tokens:
        return False
    source, output = sources[0], tokens.index("-o") + 1
    parts = split(Path(tokens[source]).read_text())
    if parts is None:
        return False
    interface, rest = parts
    flags = [t for i, t in enumerate(tokens) if i not in (source, output)]
    key = hashlib.sha256((interface + "\0" + shlex.join(flags)).encode()).hexdigest()[:32]
    target = Path(tokens[output])
    shared = directory / f"{PREFIX}{key}.o"
    model = target.with_suffix(".model.o")
    directory.mkdir(parents=True, exist_ok=True)
    lock = shared.with_suffix(".lock")
    # the first build that needs the interface compiles it beside its rest (two g++ at
    # once); another one at the same time (a first run builds the improvement's package and
    # the chunk's) compiles its rest meanwhile and waits for it
    owner = not shared.exists() and locks.claim(lock)
    try:
        with concurrent.futures.ThreadPoolExecutor(1) as beside:
            made = None
            if owner:
                made = beside.submit(_compile, tokens, source, output, interface, shared, cwd)
            _compile(tokens, source, output, rest, model, cwd)
            if made is not None:
                made.result()
    finally:
        if owner:
            lock.unlink(missing_ok=True)
    if not shared.exists():
        locks.wait(lock, shared.exists, WAIT_S)
        if not shared.exists():  # its builder failed or was stopped: built here
            _compile(tokens, source, output, interface, shared, cwd)
    subprocess.run([tokens[0], "-r", "-nostdlib", str(shared), str(model), "-o", str(target)],
                   cwd=cwd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    model.unlink()
    return True


@contextlib.contextmanager
def shared(directory: Path):
    """Inside, AOTInductor compiles a package's interface once into ``directory`` (see above)."""
    try:
        from torch._inductor import cpp_builder
    except ImportError:
        yield
        return
    whole = cpp_builder.run_compile_cmd

    def run_compile_cmd(cmd_line: str, cwd: str) -> None:
        try:
            if _build_split(cmd_line, cwd, directory):
                return
        except (OSError, subprocess.CalledProcessError, UnicodeDecodeError):
            pass  # compiled whole below, where inductor reports what fails
        whole(cmd_line, cwd)

    cpp_builder.run_compile_cmd = run_compile_cmd
    try:
        yield
    finally:
        cpp_builder.run_compile_cmd = whole
