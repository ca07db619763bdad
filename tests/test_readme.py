"""Every code block of the README and of docs/ runs here, and does what its text says.

A block is known by its file and the heading above it (:data:`BLOCKS`): a new block without a
test here fails :func:`test_every_code_block_is_run_here`. Blocks marked ``text`` (diagrams)
are not code.
"""

import os
import re
import subprocess
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def _blocks() -> dict:
    """``{(page, heading): (language, text)}`` of every fenced block but the ``text`` ones."""
    found = {}
    for page in PAGES:
        heading = None
        lines = page.read_text().splitlines()
        i = 0
        while i < len(lines):
            line = lines[i]
            if line.startswith("#"):
                heading = line.lstrip("#").strip()
            elif line.startswith("```"):
                language, body = line[3:].strip(), []
                i += 1
                while not lines[i].startswith("```"):
                    body.append(lines[i])
                    i += 1
                if language != "text":
                    key = (page.relative_to(ROOT).as_posix(), heading)
                    found.setdefault(key, []).append((language, "\n".join(body) + "\n"))
            i += 1
    return found


BLOCKS = _blocks()


def _block(page, heading, index=0):
    return BLOCKS[(page, heading)][index]


def _run_python(page, heading, index=0):
    language, text = _block(page, heading, index)
    assert language == "python"
    scope = {}
    exec(compile(text, str(ROOT / page), "exec"), scope)
    return scope


#: each block's test (its page, its heading): every one is below
COVERED = {
    ("README.md", "Set-up and the two commands"):
        "test_the_readmes_main_command_runs_the_papers_experiment",
    ("README.md", "Quickstart: your own plant"): "test_quickstart_identifies_the_plant",
    ("docs/runs.md", "When a run fails, and judging a run"):
        "test_failure_quickstart_keeps_the_partial_trajectory_and_uses_metrics",
    ("docs/critic.md", "Policy improvement through the identified model"):
        "test_policy_improvement_quickstart_learns_the_critic",
    ("docs/real-plant.md", "A real plant: the controller without the simulator"):
        "test_the_sampled_controller_on_a_simulated_rig_identifies_the_plant",
    ("docs/extending.md", "A basis"): "test_the_new_basis_has_an_exact_jacobian_and_names",
    ("docs/sweeps.md", "The space file"): "test_the_space_file_loads",
    ("docs/sweeps.md", "A cluster"): "tests/test_cluster.py",
}


def test_every_code_block_is_run_here():
    assert sorted(BLOCKS) == sorted(COVERED)
    for name in COVERED.values():
        assert name in globals() or (ROOT / name).exists(), name


def test_the_readmes_test_command_is_what_ci_runs():
    # the suite itself: CI (.ci/run) runs this block, nothing cleverer
    (_, main), (_, tests) = BLOCKS[("README.md", "Set-up and the two commands")]
    command = tests.strip().splitlines()[-1]
    assert command == "python -m pip install -e '.[test]' && python -m pytest"
    assert command in (ROOT / ".ci" / "run").read_text()


def test_the_readmes_main_command_runs_the_papers_experiment(tmp_path):
    language, text = _block("README.md", "Set-up and the two commands")
    install, run = text.strip().splitlines()[-1].split(" && ")
    # the install is the test command's: its extra holds the plots extra this one asks for
    assert language == "bash" and install == "python -m pip install -e '.[plots]'"
    assert "torchadp[sweep,plots,mujoco]" in (ROOT / "pyproject.toml").read_text()
    done = subprocess.run(run.split(), cwd=tmp_path, capture_output=True, text=True,
                          timeout=600, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert done.returncode == 0, done.stderr[-2000:]
    assert "critic_regret" in done.stdout and "7 figures" in done.stdout
    import json

    summary = json.loads((tmp_path / "runs" / "na2014" / "summary.json").read_text())
    assert summary["c_err_final"] < 1e-5 and summary["critic_regret"] < 0.025
    assert summary["improved_at_s"] == [3.0, 4.0]


def test_quickstart_identifies_the_plant():
    scope = _run_python("README.md", "Quickstart: your own plant")
    C_hat = scope["identifier"].C_hat
    truth = torch.tensor([[0.0, -1.0], [0.0, 0.0]], dtype=C_hat.dtype)
    assert (C_hat - truth).abs().max() < 1e-2
    assert scope["trajectory"].e[-1].abs().max() < 0.05


def test_failure_quickstart_keeps_the_partial_trajectory_and_uses_metrics(capsys):
    scope = _run_python("docs/runs.md", "When a run fails, and judging a run")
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
    scope = _run_python("docs/critic.md", "Policy improvement through the identified model")
    out = capsys.readouterr().out
    assert "[3.0, 4.0]" in out
    regret = (scope["J"] - scope["plant42"].J_BEST) / scope["plant42"].J_BEST
    assert regret < 0.025 and scope["admissible"]


def test_the_sampled_controller_on_a_simulated_rig_identifies_the_plant():
    scope = _run_python("docs/real-plant.md", "A real plant: the controller without the simulator")
    C = torch.tensor(scope["plant42"].C_TRUE)
    assert (scope["controller"].C_hat[0] - C).abs().max() < 1e-5
    assert not scope["controller"].counts


def test_the_new_basis_has_an_exact_jacobian_and_names(capsys):
    scope = _run_python("docs/extending.md", "A basis")
    assert (scope["J"] - scope["fd"]).abs().max() < 1e-8
    assert capsys.readouterr().out.startswith("10 ['sin(1 x)', 'sin(2 x)']")


def test_the_space_file_loads(tmp_path):
    from experiments import na2014, space

    language, text = _block("docs/sweeps.md", "The space file")
    path = tmp_path / "space.toml"
    path.write_text(text)
    loaded = space.load(path, "na2014", na2014)
    assert language == "toml" and loaded.metric == "e_rms_last_5s" and loaded.mode == "min"
    assert sorted(loaded.dimensions) == ["critic", "gamma1", "gamma2", "seed"]
    assert loaded.fixed == {"T": 10.0, "scenario": "probing"}
