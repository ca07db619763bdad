"""What the paper's main command costs as a whole process, beside the scipy script's.

    python -m benchmarks.process_wall                    # warm caches, 3 rounds
    python -m benchmarks.process_wall --rounds 5 --batch 1 1024
    python -m benchmarks.process_wall --cold             # adds a first run on empty caches

Each round runs, one after another in fresh processes (``OMP_NUM_THREADS=1``):
``python -m experiments.na2014`` (its defaults: the policy improvement), the
same with ``--critic law`` (the paper's critic law (38)), each also with
``--no-figures``, and ``benchmarks/lsoda_na2014.py`` (the same equations in
numpy, solved by LSODA: the script a researcher writes instead). Before the
rounds, one run of each experiment command fills the caches (compiled packages, inductor's);
``--cold`` times that run on cache directories that start empty (``TORCHADP_CACHE_DIR``,
``TORCHINDUCTOR_CACHE_DIR``), as a fresh clone meets them: the first command of each critic
runs eagerly and leaves its packages building in the background; each cache-filling run's
builds end before the next command starts. Prints per command the
median process wall, its ratio to the LSODA script's, and the median ``wall_s`` (the loop's
own wall, from the run's ``summary.json``). A figure, not a test: the numbers depend on the
machine and its load; the ratios are measured in the same rounds.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def timed(command: list[str], env: dict, out: Path | None = None) -> tuple[float, float | None]:
    """``(process wall, wall_s of its summary.json or None)`` of one fresh process."""
    start = time.perf_counter()
    subprocess.run(command, cwd=ROOT, env=env, check=True, stdout=subprocess.DEVNULL)
    wall = time.perf_counter() - start
    summary = None if out is None else json.loads((out / "summary.json").read_text())
    return wall, None if summary is None else summary["wall_s"]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.process_wall",
                                description=__doc__.split("\n")[0])
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--batch", type=int, nargs="+", default=[1])
    p.add_argument("--cold", action="store_true", help="time a first run on empty caches too")
    args = p.parse_args(argv)
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    with tempfile.TemporaryDirectory() as scratch:
        scratch = Path(scratch)
        commands = {}
        for batch in args.batch:
            for critic in ("improvement", "law"):
                for figures in (True, False):
                    name = (f"na2014 --batch {batch} --critic {critic}"
                            + ("" if figures else " --no-figures"))
                    out = scratch / name.replace(" ", "_")
                    commands[name] = ([sys.executable, "-m", "experiments.na2014", "--batch",
                                       str(batch), "--critic", critic, "--out", str(out)]
                                      + ([] if figures else ["--no-figures"]), out)
        lsoda = "benchmarks/lsoda_na2014.py (numpy, scipy)"
        commands[lsoda] = ([sys.executable, str(ROOT / "benchmarks" / "lsoda_na2014.py")], None)
        if args.cold:
            cold_env = {**env, "TORCHADP_CACHE_DIR": str(scratch / "packages"),
                        "TORCHINDUCTOR_CACHE_DIR": str(scratch / "inductor")}
        walls = {name: [] for name in commands}
        inner = {name: [] for name in commands}
        for name, (command, out) in commands.items():  # fill the caches, or time them empty
            wall, loop = timed(command, cold_env if args.cold else env, out)
            if args.cold and out is not None:
                print(f"cold: {name}: process {wall:.2f} s, wall_s {loop:.2f} s", flush=True)
            # a first run leaves its packages building in the background: built before the next
            subprocess.run([sys.executable, "-c", "import torchadp.aot as a; a.wait_for_builds()"],
                           cwd=ROOT, env=cold_env if args.cold else env, check=True)
        for _ in range(args.rounds):
            for name, (command, out) in commands.items():
                wall, loop = timed(command, cold_env if args.cold else env, out)
                walls[name].append(wall)
                inner[name].append(loop)
    base = statistics.median(walls[lsoda])
    width = max(map(len, commands))
    print(f"{'command':<{width}}  process s  / LSODA's  wall_s (median of {args.rounds})")
    for name in commands:
        wall = statistics.median(walls[name])
        loop = [v for v in inner[name] if v is not None]
        print(f"{name:<{width}}  {wall:9.2f}  {wall / base:8.2f}  "
              + (f"{statistics.median(loop):6.2f}" if loop else "     -"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
