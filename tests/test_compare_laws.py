"""The head-to-head of the laws: its command line, its choice of gains, compiled baselines."""

import json

import numpy as np
import pytest
import torch

from experiments import compare_laws as cmp


def test_compare_runs_every_benchmark_and_writes_the_table(tmp_path, capsys):
    out = tmp_path / "cmp"
    assert cmp.main(["--batch", "2", "--T", "0.3", "--out", str(out), "--no-figures"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary["laws"]) == set(cmp.LAWS)
    for law in cmp.LAWS:
        assert set(summary["laws"][law]) == set(cmp.BENCHMARKS)
        vl = summary["laws"][law]["vl2010"]
        assert vl["identifier"] is None and vl["identifier_gain"] is None  # the critic alone
        assert vl["runs"] == 2 and vl["sweep_runs"] == 2 * len(cmp.SWEEPS[law]["critic"])
        sweep = cmp.SWEEPS[law]
        assert len(summary["laws"][law]["linear"]["sweep"]) == len(sweep["identifier"]) * len(
            sweep["critic"])
        assert "regret" in summary["laws"][law]["na2014"]["critic"]
    text = capsys.readouterr().out
    assert all(f"{b:<8} {law:<9}" in text for b in cmp.BENCHMARKS for law in cmp.LAWS)
    assert (out / "tb" / "linear" / "rls").is_dir()


@pytest.mark.parametrize("argv,flag", [(["--batch", "0"], "--batch"), (["--T", "-1"], "--T"),
                                       (["--benchmark", "nope"], "--benchmark")])
def test_bad_flags_name_themselves_and_leave_nothing(refused, argv, flag):
    refused(cmp.main, argv, flag)


def test_choice_skips_a_gain_with_a_diverged_run_and_takes_the_fastest():
    # two critic gains x two seeds: gain 10 is faster but one of its runs diverged
    truth = {"seeds": 2, "g1": None, "g2": np.array([1.0, 1.0, 10.0, 10.0])}
    figures = {"alive": [True, True, True, False],
               "critic": {"t_1pct_s": [3.0, 4.0, 1.0, None], "final": [1e-3, 1e-3, 1e-4, None]}}
    chosen = cmp.choose(figures, truth, "vl2010")
    assert chosen["critic_gain"] == 1.0 and list(chosen["rows"]) == [0, 1]
    figures["alive"][3] = True
    figures["critic"]["t_1pct_s"][3] = 2.0
    chosen = cmp.choose(figures, truth, "vl2010")
    assert chosen["critic_gain"] == 10.0
    summary = cmp.summarize(figures | {"cost": [1.0, 2.0, 3.0, 5.0]}, chosen)
    assert summary["critic"]["t_1pct_s"] == {"median": 1.5, "worst": 2.0}
    assert summary["cost"] == {"median": 4.0, "worst": 5.0}


def test_a_never_converged_run_makes_the_worst_never():
    assert cmp._median_worst([1.0, None, 2.0]) == (2.0, None)
    assert cmp._median_worst([None, None, 1.0]) == (None, None)


@pytest.mark.compiled
@pytest.mark.parametrize("law", ["gradient", "rls"])
def test_baseline_laws_compiled_match_eager(law):
    settings = {**cmp.DEFAULTS, "batch": 1}
    runs = {}
    for compile in (False, True):
        # two whole chunks: one graph
        loop, _ = cmp.build("linear", law, settings, 0.6, compile=compile, chunk_steps=300)
        runs[compile] = loop.run()
    assert loop._part_chunk is None  # the compiled loop built no masked graph
    for name in ("x", "u", "C_hat", "W_hat"):
        torch.testing.assert_close(getattr(runs[True], name), getattr(runs[False], name),
                                   rtol=0, atol=1e-10, msg=name)
