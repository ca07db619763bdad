"""The cluster commands of ``docs/sweeps.md``, followed literally: a head, a worker, a sweep."""

import csv
import os
import re
import socket
import subprocess
from pathlib import Path

import pytest

pytest.importorskip("ray")

DOCS = Path(__file__).resolve().parents[1] / "docs" / "sweeps.md"
SPACE = """metric = "e_rms_last_5s"
mode = "min"
[fixed]
T = 0.3
compile = "off"
critic = "law"
[space]
gamma1 = { grid = [300.0, 1000.0] }
"""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _substituted(block: str, changes: dict) -> str:
    for old, new in changes.items():
        assert old in block, f"docs/sweeps.md's cluster block no longer has {old!r}"
        block = block.replace(old, new)
    return block


# on the worker of the Ray cluster's tests: one cluster at a time on this machine
@pytest.mark.xdist_group("ray_cluster")
def test_the_docs_cluster_commands_start_a_head_and_a_worker_and_run_a_sweep(tmp_path):
    block = re.search(r"## A cluster.*?```bash\n(.*?)```", DOCS.read_text(), re.S).group(1)
    port, space, out = _free_port(), tmp_path / "space.toml", tmp_path / "sweep"
    space.write_text(SPACE)
    # one machine: the worker's copy of the token is the head's file, HEAD the loopback
    script = _substituted(block, {
        "--port=6379": f"--port={port}", "HEAD:6379": f"127.0.0.1:{port}",
        "/path/to/ray-token": str(tmp_path / "ray-token"),
        "experiments/spaces/na2014-gains.toml": str(space),
        "/shared/runs/sweep-gains": str(out)})
    home = tmp_path / "home"  # a fresh machine's: no token made before
    home.mkdir()
    env = {k: v for k, v in os.environ.items() if not k.startswith("RAY_")}
    env.update(HOME=str(home), OMP_NUM_THREADS="1")
    try:
        done = subprocess.run(["bash", "-euo", "pipefail", "-c", script
                               + f"\nray status --address 127.0.0.1:{port}\n"],
                              cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    finally:
        subprocess.run(["ray", "stop", "--force"], env=env, capture_output=True, timeout=120)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-3000:]
    status = done.stdout[done.stdout.rindex("Node status"):]
    assert len(re.findall(r"^ 1 node_", status, re.M)) == 2, status
    with open(out / "trials.csv") as rows:
        trials = list(csv.DictReader(rows))
    assert sorted(float(t["gamma1"]) for t in trials) == [300.0, 1000.0]
    assert all(t["status"] == "done" for t in trials)
