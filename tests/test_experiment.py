"""The paper's experiment as a command: its outputs and its answers to bad flags."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from experiments import na2014

ROOT = Path(__file__).resolve().parents[1]


def test_summary_holds_every_figure_of_merit(tmp_path):
    code = na2014.main(["--T", "1", "--out", str(tmp_path), "--no-figures"])
    assert code == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    for key in ("settings", "C_hat", "C_true", "W_hat", "W_star", "c_err_final", "c_settle_s",
                "e_rms_last_5s", "lambda_min_P1_min_after_0_5s", "lambda_min_P2_final",
                "wall_s", "steps"):
        assert key in summary
    assert summary["steps"] == 1000
    assert summary["settings"]["gamma1"] == 350.0 and summary["settings"]["noise"] == 0.0
    assert len(summary["C_hat"]) == 3 and len(summary["C_hat"][0]) == 2
    assert list((tmp_path / "tb").glob("events.out.tfevents.*"))


def test_batch_gives_lists_per_run(tmp_path):
    na2014.main(["--scenario", "noise", "--T", "0.5", "--batch", "3", "--out", str(tmp_path),
                 "--no-figures"])
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert len(summary["W_hat"]) == 3 and len(summary["W_hat"][0]) == 3
    assert len(summary["c_err_final"]) == 3
    assert summary["settings"]["noise"] == 0.1
    assert len(set(map(tuple, summary["W_hat"]))) > 1 or len(set(summary["c_err_final"])) > 1


@pytest.mark.parametrize("flags,word", [
    (["--dt", "0"], "dt"),
    (["--gamma1", "-3"], "gain"),
    (["--k", "nan"], "k"),
    (["--scenario", "loud"], "scenario"),
    (["--x0", "1"], "x0"),
    (["--batch", "0"], "batch"),
    (["--device", "nosuchdevice"], "device"),
])
def test_bad_flags_exit_2_with_one_line(flags, word, tmp_path):
    proc = subprocess.run([sys.executable, "-m", "experiments.na2014", "--out", str(tmp_path),
                           "--T", "0.01", *flags], cwd=ROOT, capture_output=True, text=True)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and word in lines[0] and "Traceback" not in proc.stderr
