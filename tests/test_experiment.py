"""The paper's experiment as a command: its outputs and its answers to bad flags."""

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from experiments import na2014
from torchadp.bases import RandomFourier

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
    for run in ("estimates", "truth"):  # named runs in TensorBoard
        assert list((tmp_path / "tb" / run).glob("events.out.tfevents.*"))


def test_batch_gives_lists_per_run(tmp_path):
    na2014.main(["--scenario", "noise", "--T", "0.5", "--batch", "3", "--out", str(tmp_path),
                 "--no-figures"])
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert len(summary["W_hat"]) == 3 and len(summary["W_hat"][0]) == 3
    assert len(summary["c_err_final"]) == 3
    assert summary["settings"]["noise"] == 0.1
    assert len(set(map(tuple, summary["W_hat"]))) > 1 or len(set(summary["c_err_final"])) > 1


def test_probing_scenario_excites_through_the_input_and_reports_the_regret(tmp_path):
    na2014.main(["--scenario", "probing", "--T", "2", "--batch", "2",
                 "--compile", "off", "--out", str(tmp_path), "--no-figures"])
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["settings"]["noise"] == 0.0 and summary["settings"]["probe_amplitude"] == 0.5
    assert summary["W_best"] == na2014.model.W_BEST and summary["J_best"] == na2014.model.J_BEST
    assert len(summary["critic_regret"]) == 2 and all(summary["critic_admissible"])
    # independent phases per run: the two runs' critics moved differently
    assert summary["W_hat"][0] != summary["W_hat"][1]
    # the regret of run 0 over time, every 0.5 s, starting at W(0)'s
    curve = summary["critic_regret_curve"]
    assert curve["t"] == [0.0, 0.5, 1.0, 1.5, 2.0] and len(curve["regret"]) == 5
    j0 = (na2014.model.J_W0 - na2014.model.J_BEST) / na2014.model.J_BEST
    assert curve["regret"][0] == pytest.approx(j0, abs=1e-6)


def test_a_box_of_initial_states_is_drawn_per_run_from_the_seed():
    like = {"dtype": torch.float64}
    s = {**na2014.DEFAULTS, "batch": 64, "x0_box": 0.5}
    x0 = na2014.initial_states(s, like)
    assert x0.shape == (64, 2) and x0.abs().max() <= 0.5 and x0.abs().max() > 0.4
    assert torch.equal(x0, na2014.initial_states(s, like))
    assert not torch.equal(x0, na2014.initial_states({**s, "seed": 1}, like))
    assert torch.equal(na2014.initial_states(na2014.DEFAULTS, like), torch.zeros(2, **like))


def test_least_squares_flag_gives_the_identifier_law_its_least_squares_form():
    def law(*flags):
        s = na2014.settings_from_args(na2014.build_parser().parse_args(list(flags)))
        return na2014.build(s, regressor=RandomFourier(2, 40, seed=0)).identifier_law
    group = law("--least-squares", "1e-4", "--gamma1", "50").param_groups[0]
    assert group["least_squares"] == 1e-4 and group["recursive"] and group["gain"] == 50.0
    assert law().param_groups[0]["least_squares"] is None  # the paper's law by default


def test_each_scenario_has_its_gains_and_flags_override_them():
    def settings(*flags):
        return na2014.settings_from_args(na2014.build_parser().parse_args(list(flags)))
    gains = ("gamma1", "gamma2", "critic_gate")
    assert [settings()[k] for k in gains] == [350.0, 0.2, 0.05]
    assert [settings("--scenario", "noise")[k] for k in gains] == [350.0, 0.2, 0.05]
    assert [settings("--scenario", "probing")[k] for k in gains] == [3000.0, 1.0, None]
    changed = settings("--scenario", "probing", "--gamma1", "500", "--critic-gate", "0.1")
    assert [changed[k] for k in gains] == [500.0, 1.0, 0.1]
    probing = settings("--scenario", "probing")
    assert probing["critic_lower"] == [None, -1.0, 1.2] and probing["critic_upper"] == [None, 1.0, 3.0]
    assert settings()["critic_lower"] is None
    free = settings("--scenario", "probing", "--critic-lower", "none", "none", "-5")
    assert free["critic_lower"] == [None, None, -5.0]
    assert settings("--critic-gate", "none")["critic_gate"] is None


def test_a_generic_regressor_and_a_residual_gate_reach_the_loop():
    from torchadp.bases import RandomFourier

    s = na2014.settings_from_args(na2014.build_parser().parse_args(
        ["--improve-gate-on", "residual", "--improve-gate", "0.05"]))
    loop = na2014.build(s, regressor=RandomFourier(2, 20, seed=0))
    assert (loop.improvement.gate_on, loop.improvement.gate) == ("residual", 0.05)
    ident = loop.controller.identifier
    assert ident.p == 20 and not ident.C_hat.any()  # learnt from zero: no truth for C
    assert "C" not in loop.truth and "W" in loop.truth
    assert "C" in na2014.build(s).truth


@pytest.mark.parametrize("flags,word", [
    (["--probe-amplitude", "-1"], "--probe-amplitude"),
    (["--probe-until", "0"], "--probe-until"),
    (["--dt", "0"], "dt"),
    (["--gamma1", "-3"], "--gamma1"),
    (["--dt", "-1"], "--dt"),
    (["--critic-gate", "0"], "--critic-gate"),
    (["--noise-hold", "0"], "--noise-hold"),
    (["--log-every", "0"], "--log-every"),
    (["--k", "nan"], "k"),
    (["--scenario", "loud"], "scenario"),
    (["--x0", "1"], "x0"),
    (["--x0-box", "0"], "--x0-box"),
    (["--least-squares", "0"], "--least-squares"),
    (["--critic-lower", "0", "0", "2", "--critic-upper", "1", "1", "1"], "--critic-lower"),
    (["--critic-lower", "nan", "0", "0"], "--critic-lower"),
    (["--batch", "0"], "batch"),
    (["--device", "nosuchdevice"], "device"),
])
def test_bad_flags_exit_2_with_one_line(flags, word, tmp_path):
    proc = subprocess.run([sys.executable, "-m", "experiments.na2014", "--out", str(tmp_path),
                           "--T", "0.01", *flags], cwd=ROOT, capture_output=True, text=True)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and word in lines[0] and "Traceback" not in proc.stderr


def test_help_shows_every_default_and_the_usage_line():
    proc = subprocess.run([sys.executable, "-m", "experiments.na2014", "--help"], cwd=ROOT,
                          capture_output=True, text=True)
    assert proc.returncode == 0 and proc.stdout.startswith("usage: python -m experiments.na2014")
    options = [a for a in na2014.build_parser()._actions if a.dest not in ("help",)]
    text = " ".join(proc.stdout.split())
    for action in options:
        assert action.help, action.dest
        assert f"(default: {action.default})" in text, action.dest


def test_a_horizon_shorter_than_the_windows_gives_a_result(tmp_path, capsys):
    assert na2014.main(["--T", "0.1", "--out", str(tmp_path), "--no-figures"]) == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["steps"] == 100 and summary["lambda_min_P1_min_after_0_5s"] is None
    assert summary["e_rms_last_5s"] > 0  # over the 0.1 s there are
    out = capsys.readouterr().out
    assert "c_err_final (||C_hat - C||_F)" in out


@pytest.mark.parametrize("existing", [False, True])
def test_a_refused_run_leaves_no_file_behind(tmp_path, existing, monkeypatch):
    started = _started_figure_processes(monkeypatch)
    out = tmp_path / "out"
    if existing:
        (out / "tb").mkdir(parents=True)
        (out / "keep.txt").write_text("mine")
    for flags in (["--dt", "-1"], ["--device", "nosuchdevice"]):
        assert na2014.main(["--out", str(out), "--T", "0.01", *flags]) == 2
    left = sorted(p.relative_to(tmp_path).as_posix() for p in tmp_path.rglob("*"))
    assert left == (["out", "out/keep.txt", "out/tb"] if existing else [])
    # the figures' process, started before the refusal, has ended
    assert started and all(f.process.poll() is not None for f in started)


def _started_figure_processes(monkeypatch) -> list:
    pytest.importorskip("matplotlib")
    started = []

    class Recorded(na2014.FigureProcess):
        def __init__(self):
            super().__init__()
            started.append(self)

    monkeypatch.setattr(na2014, "FigureProcess", Recorded)
    return started


def test_the_figures_are_drawn_by_a_second_process(tmp_path, capsys, monkeypatch):
    started = _started_figure_processes(monkeypatch)
    assert na2014.main(["--T", "1", "--out", str(tmp_path)]) == 0
    names = ["fig1_identifier", "fig2_critic", "fig3_excitation", "fig4_tracking", "fig5_error",
             "fig6_control", "fig7_policy_cost"]
    assert sorted(p.stem for p in tmp_path.glob("*.png")) == names
    for name in names:  # 7 x 4 in at 110 dpi
        head = (tmp_path / f"{name}.png").read_bytes()[:24]
        assert head[:8] == b"\x89PNG\r\n\x1a\n"
        width, height = (int.from_bytes(head[k:k + 4], "big") for k in (16, 20))
        assert (width, height) == (770, 440)
    assert capsys.readouterr().out.rstrip().endswith(", 7 figures")
    assert len(started) == 1 and started[0].process.returncode == 0


def test_a_failed_figure_process_is_an_error_after_the_summary(tmp_path, capsys, monkeypatch):
    _started_figure_processes(monkeypatch)
    monkeypatch.setattr(na2014, "figure_data", lambda tr: {})  # it cannot draw this
    assert na2014.main(["--T", "0.1", "--out", str(tmp_path)]) == 1
    assert "error: the figures' process failed (exit status 1)" in capsys.readouterr().err
    assert (tmp_path / "summary.json").exists() and not list(tmp_path.glob("*.png"))


def test_a_started_figure_process_is_stopped_when_the_flags_want_no_figures(tmp_path):
    pytest.importorskip("matplotlib")
    painter = na2014.FigureProcess()
    assert na2014.main(["--T", "0.1", "--out", str(tmp_path), "--no-figures"],
                       painter=painter) == 0
    assert painter.process.poll() is not None and not list(tmp_path.glob("*.png"))


def test_some_figures_are_drawn_by_a_fork_whose_failure_is_the_processs(tmp_path):
    pytest.importorskip("matplotlib")
    import pickle

    import numpy as np

    from experiments import na2014_figures

    if not hasattr(__import__("os"), "fork"):
        pytest.skip("no fork here: the figures are drawn one after the other")
    t = np.linspace(0.0, 1.0, 11)
    data = {"t": t, "C_true": np.ones((3, 2)), "C_hat": np.ones((11, 3, 2)),
            "W_star": np.ones(3), "W_best": np.ones(3), "W_hat": np.ones((11, 3)),
            "excitation_identifier": t, "excitation_critic": t, "J_best": 1.0, "J_W0": 2.0}
    # Figs. 1-3 and 7 can be drawn, but not Figs. 4-6 (no x, xd, e, u): the fork fails after
    # its Fig. 2
    messages = pickle.dumps((str(tmp_path), data)) + pickle.dumps({"t": [0.0], "J": [1.5]})
    proc = subprocess.run([sys.executable, "-m", na2014_figures.__name__], input=messages,
                          cwd=ROOT, capture_output=True, timeout=120)
    assert proc.returncode == 1
    err = proc.stderr.decode()
    assert na2014_figures.FORKED == (2, 4, 5, 6)
    assert "KeyError: 'x'" in err and "drawing Figs. 2, 4, 5, 6 failed (exit status 1)" in err
    assert sorted(p.stem for p in tmp_path.glob("*.png")) == [
        "fig1_identifier", "fig2_critic", "fig3_excitation", "fig7_policy_cost"]


def test_the_command_exits_with_mains_status_after_its_exit_handlers(tmp_path):
    # experiments._cli.exit_process skips the interpreter's teardown, not atexit or buffers
    code = ("import atexit, sys; from experiments._cli import exit_process; "
            "atexit.register(lambda: print('exit handler ran')); "
            "print('buffered', end=''); sys.stdout.write(' out'); exit_process(3)")
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True,
                          text=True, timeout=60, stdin=subprocess.DEVNULL)
    assert proc.returncode == 3, proc.stderr
    assert proc.stdout == "buffered outexit handler ran\n"


def test_a_commands_imports_are_not_collected_and_stay_frozen_after(tmp_path):
    # experiments._cli.imports_frozen: a fresh process, so that freezing touches no test's objects
    code = ("import gc; from experiments._cli import imports_frozen\n"
            "before = gc.get_freeze_count()\n"
            "with imports_frozen():\n"
            "    inside = gc.isenabled(); import fractions; made = [[] for _ in range(1000)]\n"
            "print(inside, gc.isenabled(), gc.get_freeze_count() - before >= 1000)\n"
            "gc.disable()\n"
            "with imports_frozen():\n"
            "    pass\n"
            "print(gc.isenabled())")
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True,
                          text=True, timeout=60, stdin=subprocess.DEVNULL)
    assert proc.stdout.split() == ["False", "True", "True", "False"], proc.stderr


def test_the_main_command_draws_its_figures_from_a_process_started_before_torch(tmp_path):
    pytest.importorskip("matplotlib")
    code = ("import sys; from experiments import _command; "
            "import experiments.na2014_figures as f; started = []; "
            "init = f.FigureProcess.__init__; "
            "f.FigureProcess.__init__ = lambda self: (started.append('torch' in sys.modules), "
            "init(self))[1]; "
            "import atexit; atexit.register(lambda: print('started with torch:', started)); "
            "_command.na2014(sys.argv[1:])")
    proc = subprocess.run([sys.executable, "-c", code, "--T", "0.2", "--out", str(tmp_path)],
                          cwd=ROOT, capture_output=True, text=True, timeout=300,
                          stdin=subprocess.DEVNULL)
    assert proc.returncode == 0, proc.stderr
    assert "7 figures" in proc.stdout and "started with torch: [False]" in proc.stdout
    assert len(list(tmp_path.glob("fig*.png"))) == 7


def test_loss_of_excitation_is_a_finding_in_the_printed_summary(tmp_path):
    # the critic learning from t = 0 with a fast forgetting rate: P2 empties by 5 s
    proc = subprocess.run([sys.executable, "-m", "experiments.na2014", "--T", "6", "--ell", "10",
                           "--critic", "law", "--critic-gate", "none", "--out", str(tmp_path), "--no-figures",
                           "--compile", "off"], cwd=ROOT, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert "finding: loss of excitation: lambda_min(P2)" in proc.stdout
    assert "ExcitationWarning" not in proc.stderr


def test_the_lsoda_script_has_the_papers_constants_and_the_experiments_settings():
    from benchmarks import lsoda_na2014 as script
    from models import na2014 as model

    assert (script.A, script.B, script.R) == (model.A, model.B, model.R)
    assert script.SETTINGS == {k: na2014.DEFAULTS[k] for k in script.SETTINGS}
