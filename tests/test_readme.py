"""The README's quickstart runs and does what it says."""

import re
from pathlib import Path

import torch

README = Path(__file__).resolve().parents[1] / "README.md"


def _run_block(heading):
    block = re.search(heading + r".*?```python\n(.*?)```", README.read_text(), re.S).group(1)
    scope = {}
    exec(compile(block, str(README), "exec"), scope)
    return scope


def test_quickstart_identifies_the_plant():
    scope = _run_block("## Quickstart: your own plant")
    C_hat = scope["identifier"].C_hat
    truth = torch.tensor([[0.0, -1.0], [0.0, 0.0]], dtype=C_hat.dtype)
    assert (C_hat - truth).abs().max() < 1e-2
    assert scope["trajectory"].e[-1].abs().max() < 0.05


def test_failure_quickstart_keeps_the_partial_trajectory_and_uses_metrics(capsys):
    scope = _run_block("## Quickstart: when a run fails")
    out = capsys.readouterr().out
    # the state and the control run away together: which passes the guard's bound first is a
    # near tie that the machine's arithmetic decides (the control here on 2026-12-17, both
    # before and after that day's changes; the state elsewhere)
    assert re.search(r"diverged: (state|control) at t = \d+\.\d\d s", out), out
    assert "C_hat settles (5%) at [" in out
    tr = scope["trajectory"]  # the second, stabilised run
    # the LQR loop's slow pole is at -0.99: |e| falls from 1.1 to about 0.012 by 5 s
    assert scope["metrics"].rms_last(tr.t, tr.e, 2.0).item() < 0.1
    assert tr.e[-1].norm() < 0.02
    assert (tr.C_hat[-1, 0] - scope["C"]).abs().max() < 1e-3


def test_policy_improvement_quickstart_learns_the_critic(capsys):
    scope = _run_block("### Quickstart: the critic by policy improvement")
    out = capsys.readouterr().out
    assert "[3.0, 4.0]" in out
    regret = (scope["J"] - scope["plant42"].J_BEST) / scope["plant42"].J_BEST
    assert regret < 0.025 and scope["admissible"]
