"""The generic-bases table as a sweep against its rows one after another: wall and numbers.

    python -m benchmarks.sweep_throughput                  # the whole table (about 25 min)
    python -m benchmarks.sweep_throughput --T 2 --heldout-T 1   # a quick check of the script

Runs, as processes, one after the other: ``python -m experiments.generic_bases``
(its 12 regressor rows and 3 critic rows in turn) and ``python -m
experiments.sweep generic_bases --space experiments/spaces/generic_bases.toml``
(each row a trial, over every core). Prints both walls, their ratio (the
sweep's throughput over the rows') and the largest relative difference of any
figure of any row between the two (``wall_s`` aside). Run it on a quiet
machine after one run of either (so both find the compiled packages built).
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import tempfile
import time
from pathlib import Path

SPACE = Path(__file__).resolve().parent.parent / "experiments" / "spaces" / "generic_bases.toml"


def _timed(argv) -> float:
    started = time.perf_counter()
    subprocess.run([sys.executable, "-m", *argv], check=True, stdout=subprocess.DEVNULL)
    return time.perf_counter() - started


def _difference(a, b) -> float:
    """The largest relative difference between two rows' numbers (lists entry by entry)."""
    if isinstance(a, list):
        return max([_difference(x, y) for x, y in zip(a, b)] or [0.0]) if len(a) == len(
            b) else math.inf
    if isinstance(a, (int, float)) and not isinstance(a, bool):
        if not isinstance(b, (int, float)):
            return math.inf
        return abs(a - b) / max(abs(a), abs(b), 1e-300) if a != b else 0.0
    return 0.0 if a == b else math.inf


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--T", type=float, default=None, help="horizon of each row (default: 40 s)")
    p.add_argument("--heldout-T", type=float, default=None, help="the held-out run's (10 s)")
    p.add_argument("--keep", default=None, metavar="DIR",
                   help="keep both runs' outputs there (default: a temporary directory)")
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory() as scratch:
        tmp = Path(args.keep or scratch)
        tmp.mkdir(parents=True, exist_ok=True)
        space, flags = SPACE, []
        changes = {k: v for k, v in (("T", args.T), ("heldout_T", args.heldout_T)) if v}
        if changes:
            space = tmp / "space.toml"
            space.write_text(SPACE.read_text() + "\n[fixed]\n" + "".join(
                f"{k} = {v!r}\n" for k, v in changes.items()))
            flags = [f for k, v in changes.items() for f in (f"--{k.replace('_', '-')}", str(v))]
        rows_wall = _timed(["experiments.generic_bases", "--out", str(tmp / "rows"),
                            "--no-figures", *flags])
        sweep_wall = _timed(["experiments.sweep", "generic_bases", "--space", str(space),
                             "--out", str(tmp / "sweep"), "--no-figures"])
        table = json.loads((tmp / "rows" / "summary.json").read_text())
        trials = json.loads((tmp / "sweep" / "trials.json").read_text())
    worst, compared, walls = 0.0, 0, []
    for row in table["rows"] + table["critic_rows"]:
        key = ("critic", row["critic"]) if "critic" in row else ("basis", row["basis"])
        match = [t for t in trials if t.get(key[0]) == key[1]
                 and t.get("features", row["features"]) == row["features"]]
        if len(match) != 1:
            print(f"row {key}: {len(match)} trials match")
            return 1
        for name, value in row.items():
            if name != "wall_s":
                worst = max(worst, _difference(value, match[0][name]))
                compared += 1
        walls.append((row["wall_s"], match[0]["wall_s"]))
    print(f"rows one after another: {rows_wall:.1f} s; as a sweep: {sweep_wall:.1f} s; "
          f"throughput ratio {rows_wall / sweep_wall:.2f}")
    print(f"{compared} figures of {len(trials)} rows compared: largest relative difference "
          f"{worst:.3g}")
    alone, beside = (sum(w) for w in zip(*walls))
    print(f"the rows' loops: {alone:.1f} s one after another, {beside:.1f} s as trials two at a "
          f"time ({beside / alone:.2f}x each)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
