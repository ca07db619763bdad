"""The main command and the test suite on each end of the supported torch range.

    python -m benchmarks.torch_versions                      # torch 2.4.1 and 2.14.1
    python -m benchmarks.torch_versions --versions 2.4.1 --skip-tests
    python -m benchmarks.torch_versions --tests tests/test_compiled.py tests/test_aot.py

For each torch version: a virtual environment of its own (under ``--venvs``,
kept for the next time), that torch installed first, then torchadp with its
test extra under a constraint that keeps that torch; then, in fresh
processes with empty package and inductor caches, the main command
(``python -m experiments.na2014 --no-figures``) twice, cold and warm, and
the tests (the whole suite, or ``--tests``; the compiled paths' tests skip
on a torch older than they are tested on, :func:`torchadp.compile.supported`).
Prints per version the process walls, the run's figures (they should agree
across versions to their printed digits) and the tests' outcome. A figure, not a test:
installing torch downloads gigabytes (PyPI's builds of torch are CUDA builds).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
#: the lowest and the newest torch the package's range admits (pyproject.toml)
VERSIONS = ("2.4.1", "2.14.1")
FIGURES = ("c_err_final", "e_rms_last_5s", "critic_regret", "improved_at_s")


def environment(version: str, root: Path) -> Path:
    """The Python of a virtual environment with torch ``version`` and torchadp installed."""
    venv = root / f"torch-{version}"
    python = venv / "bin" / "python"
    if not python.exists():
        subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    check = subprocess.run([str(python), "-c", "import torch, torchadp; print(torch.__version__)"],
                           capture_output=True, text=True)
    if check.returncode != 0 or not check.stdout.startswith(version):
        pip = [str(python), "-m", "pip", "install", "-q"]
        subprocess.run(pip + [f"torch=={version}"], check=True)
        with tempfile.NamedTemporaryFile("w", suffix=".txt", delete=False) as keep:
            keep.write(f"torch=={version}\n")
        subprocess.run(pip + ["-c", keep.name, "-e", f"{ROOT}[test]"], check=True)
    return python


def timed(command: list, env: dict) -> tuple[float, subprocess.CompletedProcess]:
    start = time.perf_counter()
    done = subprocess.run(command, cwd=ROOT, env=env, capture_output=True, text=True)
    return time.perf_counter() - start, done


def run_version(python: Path, tests: list | None) -> dict:
    out = {}
    with tempfile.TemporaryDirectory() as scratch:
        scratch = Path(scratch)
        env = {**os.environ, "OMP_NUM_THREADS": "1",
               "TORCHADP_CACHE_DIR": str(scratch / "packages"),
               "TORCHINDUCTOR_CACHE_DIR": str(scratch / "inductor")}
        command = [str(python), "-m", "experiments.na2014", "--no-figures", "--quiet"]
        for name in ("cold", "warm"):
            run = scratch / name
            wall, done = timed(command + ["--out", str(run)], env)
            out[f"{name}_s"] = round(wall, 2)
            if done.returncode != 0:
                out[f"{name}_error"] = done.stderr.strip().splitlines()[-1:]
                continue
            summary = json.loads((run / "summary.json").read_text())
            out.update({key: summary[key] for key in FIGURES})
            if name == "cold":  # a cold run leaves its packages building for the next one
                subprocess.run([str(python), "-c", "import torchadp.aot as a; a.wait_for_builds()"],
                               cwd=ROOT, env=env, check=False)
        if tests is not None:
            wall, done = timed([str(python), "-m", "pytest", "-p", "no:cacheprovider", "-rs",
                                *tests], {**env, "TORCHADP_CACHE_DIR": ""})
            lines = done.stdout.strip().splitlines() or ["?"]
            out["tests"] = next((line for line in reversed(lines) if " passed" in line
                                 or " failed" in line), lines[-1]).strip("= ")
            out["tests_s"] = round(wall, 1)
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.torch_versions",
                                description=__doc__.split("\n")[0])
    p.add_argument("--versions", nargs="+", default=list(VERSIONS))
    p.add_argument("--venvs", type=Path, default=Path.home() / ".cache" / "torchadp-venvs",
                   help="where the environments are made and kept")
    p.add_argument("--skip-tests", action="store_true", help="the main command alone")
    p.add_argument("--tests", nargs="+", default=[], metavar="PATH",
                   help="these tests, not the whole suite")
    args = p.parse_args(argv)
    args.venvs.mkdir(parents=True, exist_ok=True)
    for version in args.versions:
        python = environment(version, args.venvs)
        result = run_version(python, None if args.skip_tests else args.tests)
        print(f"torch {version}: " + ", ".join(f"{k} {v}" for k, v in result.items()), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
