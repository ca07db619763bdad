"""The generic-scaling table's command: its rows, its figures' meaning, its refusals."""

import json

import pytest
import torch

from experiments import generic_scaling as gs
from models import converse_hjb


def test_a_short_row_writes_its_figures(tmp_path):
    assert gs.main(["--rows", "converse:2:white-poly:2", "converse:2:exact", "--T", "0.3",
                    "--compile", "off", "--out", str(tmp_path)]) == 0
    rows = json.loads((tmp_path / "summary.json").read_text())["rows"]
    assert [r["row"] for r in rows] == ["converse:2:white-poly:2", "converse:2:exact"]
    assert set(gs.ROW_KEYS) <= set(rows[0])
    assert rows[0]["p"] == 5 and rows[1]["p"] == 2 and rows[0]["l"] == 3
    # the law's least-squares form learns the exact regressor's model in 0.3 s; the paper's
    # law, at the same gain, is still far off
    assert rows[1]["tube_err"] < 1e-3
    assert gs.main(["--rows", "converse:2:exact", "--T", "0.3", "--compile", "off",
                    "--least-squares", "none", "--out", str(tmp_path / "paper")]) == 0
    paper = json.loads((tmp_path / "paper" / "summary.json").read_text())["rows"][0]
    assert paper["tube_err"] > 100 * rows[1]["tube_err"]
    assert rows[0]["regret_w0"] == pytest.approx(
        converse_hjb.seeded(2, seed=0, spread=0.5).policy_regret(
            converse_hjb.quadratic_weights(torch.eye(2).numpy())), rel=1e-9)


def test_the_model_error_is_zero_for_the_true_model():
    plant = converse_hjb.seeded(3, seed=1, input_gain="constant")
    x = gs.tube_states(torch.zeros(10, 3, dtype=torch.float64), 0.3)
    assert gs.model_error(torch.tensor(plant.C), plant.regressor(), plant.unknown_part, x) < 1e-14


@pytest.mark.parametrize("row, word", [
    ("converse:8", "plant:n:basis"), ("tank:8:exact", "plant"), ("pendulums:5:exact", "even"),
    ("converse:8:spline:3", "basis"), ("converse:8:poly", "size"), ("converse:8:rff:0", "size"),
])
def test_bad_rows_are_refused(tmp_path, row, word, capsys):
    with pytest.raises(ValueError, match=word):
        gs.parse_row(row)
    assert gs.main(["--rows", row, "--out", str(tmp_path / "x")]) == 2
    assert not (tmp_path / "x").exists()


@pytest.mark.parametrize("flag", ["--probe-band", "--least-squares", "--ell"])
def test_bad_settings_are_refused(tmp_path, flag):
    assert gs.main(["--rows", "converse:2:exact", flag, "-1", "--out", str(tmp_path / "x")]) == 2
    assert not (tmp_path / "x").exists()
