"""Sweeps on Ray Tune: the space file, a real two-node cluster, a killed worker, a resume.

The cluster tests share one Ray cluster of two nodes (a head and a worker, one
CPU each) on this machine; their trials are short eager runs of the paper's
plant (the probing scenario: its critic law, no package to build).
"""

import math
import os
import signal
import socket

import pytest
from ray import tune

from experiments import _trial, na2014, space as spaces, sweep
from experiments._ray_tune import run

SPACES = os.path.join(os.path.dirname(sweep.__file__), "spaces")
#: the trials' run: long enough for a report (every simulated second) mid-trial
FIXED = {"T": 1.5, "scenario": "probing"}
GRID = "[fixed]\nT = 1.5\nscenario = 'probing'\n[space]\ngamma1 = { grid = [300.0, 3000.0] }\n"


def _write(tmp_path, text, name="space.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


@pytest.mark.parametrize("body,names", [
    ("[space]\ngamma = { grid = [1.0] }", "space.gamma: 'gamma' is not a parameter"),
    ("[fixed]\ngamma = 1.0", "fixed.gamma: 'gamma' is not a parameter"),
    ("[space]\ngamma1 = { uniform = [5.0, 5.0] }", "space.gamma1.uniform: empty range"),
    ("[space]\nseed = { integer = [3, 1] }", "space.seed.integer: empty range"),
    ("[space]\ngamma1 = { grid = [] }", "space.gamma1.grid: empty"),
    ("[space]\ngamma1 = { grid = [1.0, 'fast'] }", "space.gamma1.grid[1]: gamma1 must be a number"),
    ("[space]\nseed = { uniform = [0.0, 1.0] }", "space.seed.uniform: seed takes integers"),
    ("[fixed]\nscenario = 'windy'", "fixed.scenario: scenario must be one of"),
    ("[space]\ngamma1 = { normal = [0, 1] }", "space.gamma1: unknown kind 'normal'"),
    ("[space]\ngamma1 = { loguniform = [0.0, 1.0] }", "needs low > 0"),
    ("[space]\ngamma1 = { grid = [300.0, -1.0] }", "space.gamma1 = -1.0: --gamma1 must be"),
    ("[fixed]\nT = 2.0\n[space]\nT = { grid = [1.0] }", "space.T: 'T' is also set in fixed"),
    ("speed = 3", "unknown key 'speed'"),
    ("[space\n", "not valid TOML"),
])
def test_a_bad_space_file_exits_2_naming_the_field_and_leaves_nothing(tmp_path, capsys, body,
                                                                       names):
    path, out = _write(tmp_path, body), tmp_path / "out"
    with pytest.raises(SystemExit) as stop:
        sweep.main(["na2014", "--space", str(path), "--out", str(out)])
    assert stop.value.code == 2
    err = capsys.readouterr().err
    assert names in err and str(path) in err and len(err.splitlines()) == 1
    assert not out.exists()


def test_an_address_where_no_cluster_answers_exits_2_naming_it(tmp_path, capsys):
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as stop:
        sweep.main(["na2014", "--space", str(_write(tmp_path, GRID)), "--out", str(out),
                    "--address", f"127.0.0.1:{port}"])
    assert stop.value.code == 2
    assert f"--address 127.0.0.1:{port}: no Ray cluster answers there" in capsys.readouterr().err
    assert not out.exists()


def test_the_shipped_spaces_load_and_the_generic_table_is_its_rows():
    from experiments import generic_bases

    for name in os.listdir(SPACES):
        module = __import__(f"experiments.{name.split('.')[0].split('-')[0]}",
                            fromlist=["trial"])
        spaces.load(os.path.join(SPACES, name), module.__name__, module)
    table = spaces.load(os.path.join(SPACES, "generic_bases.toml"), "generic_bases",
                        generic_bases)
    rows = table.dimensions["row"].values
    assert table.grid_size() == len(generic_bases.TABLE) + len(generic_bases.CRITICS)
    assert sorted((r["basis"], r["features"]) for r in rows if "basis" in r) == sorted(
        generic_bases.TABLE)
    assert sorted(r["critic"] for r in rows if "critic" in r) == sorted(generic_bases.CRITICS)
    assert spaces.parameters_of({"row": {"basis": "poly", "features": 10}, "seed": 3},
                                table) == {"basis": "poly", "features": 10, "seed": 3}


def test_a_trial_config_takes_the_commands_flags_by_name():
    config = {"gamma1": 500.0, "x0": [0.5, -0.25], "critic_gate": None, "scenario": "probing"}
    flags = ["--gamma1", "500", "--x0", "0.5", "-0.25", "--critic-gate", "none",
             "--scenario", "probing"]
    assert na2014.trial_settings(config) == na2014.settings_from_args(
        na2014.build_parser().parse_args(flags))
    with pytest.raises(ValueError, match="x0 must be a list of 2 values, each a number"):
        na2014.trial_settings({"x0": [0.5]})
    assert _trial.scalars({"a": [1.0, 3.0], "b": [2.0], "c": [1.0, None], "d": math.inf},
                          "abcd") == {"a": 2.0, "a_worst": 3.0, "b": 2.0, "c": None,
                                      "c_worst": None, "d": None}
    assert spaces.ranked({"e": 0.5}, "e", "min")["rank"] == 0.5
    assert spaces.ranked({"e": 0.5, "diverged": True}, "e", "max")["rank"] == -math.inf
    assert "rank" not in spaces.ranked({"time_s": 1.0}, "e", "min")


# -- a real cluster ----------------------------------------------------------------------------
#: the tests of the cluster run on one xdist worker, so that they start one cluster, not one each
on_the_cluster = pytest.mark.xdist_group("ray_cluster")


@pytest.fixture(scope="module")
def cluster():
    from ray.cluster_utils import Cluster

    nodes = Cluster(initialize_head=True,
                    head_node_args={"num_cpus": 1, "include_dashboard": False})
    nodes.add_node(num_cpus=1)
    nodes.wait_for_nodes()
    yield nodes
    nodes.shutdown()


_direct = {}


def direct(gamma1, gamma2=None):
    """The trial's figures run here, in this process, without Ray (once per config)."""
    config = {**FIXED, "gamma1": gamma1, **({} if gamma2 is None else {"gamma2": gamma2})}
    key = tuple(sorted(config.items()))
    if key not in _direct:  # (under the tests' float64 default: a worker has float32's)
        _direct[key] = na2014.trial(config, lambda figures: None)
    return _direct[key]


def _same_figures(row, figures):
    for key, value in figures.items():
        if key == "wall_s":
            continue
        if isinstance(value, float):
            assert row[key] == pytest.approx(value, rel=1e-10, abs=1e-14), key
        else:
            assert row[key] == value, key


def _space(tmp_path, text):
    return spaces.load(_write(tmp_path, text), "na2014", na2014)


@on_the_cluster
def test_a_grid_on_two_nodes_gives_the_direct_runs_figures(cluster, tmp_path):
    space = _space(tmp_path, GRID + "gamma2 = { grid = [0.5, 1.0] }\n")
    rows = run("na2014", space, tmp_path / "out", metric="e_rms_last_5s", mode="min",
               address=cluster.address)
    assert len(rows) == 4 and all(r["status"] == "done" for r in rows)
    nodes = {node.node_id for node in cluster.list_all_nodes()}
    assert {r["node_id"] for r in rows} == nodes and len(nodes) == 2  # both nodes ran trials
    for r in rows:
        _same_figures(r, direct(r["gamma1"], r["gamma2"]))
        assert r["rank"] == r["e_rms_last_5s"]
        assert (tmp_path / "out" / "tb" / r["trial"] / "estimates").is_dir()


class KillFirstWorker(tune.Callback):
    """Kills the worker of the first trial at its first report (mid-run), once."""

    def __init__(self):
        self.killed = None

    def on_trial_result(self, iteration, trials, trial, result, **info):
        if self.killed is None and result.get("attempt") == 1 and not result.get("final"):
            self.killed = trial.trial_id
            os.kill(result["pid"], signal.SIGKILL)


@on_the_cluster
def test_a_worker_killed_mid_trial_has_its_trial_retried(cluster, tmp_path):
    killer = KillFirstWorker()
    rows = run("na2014", _space(tmp_path, GRID), tmp_path / "out", metric="e_rms_last_5s",
               mode="min", address=cluster.address, callbacks=[killer])
    assert killer.killed is not None
    assert [r["status"] for r in rows] == ["done", "done"]
    assert sorted(r["retries"] for r in rows) == [0, 1]
    for r in rows:  # the retried trial ran again from t = 0: the direct run's figures
        _same_figures(r, direct(r["gamma1"]))


class InterruptAtFirstEnd(tune.Callback):
    """Sends this process SIGINT (Ctrl-C) when the first trial ends, once (a resumed sweep
    restores its callbacks: the flag is the class's, this process's)."""

    fired = False

    def on_trial_complete(self, iteration, trials, trial, **info):
        if not InterruptAtFirstEnd.fired:
            InterruptAtFirstEnd.fired = True
            os.kill(os.getpid(), signal.SIGINT)


@on_the_cluster
def test_an_interrupted_sweep_resumes_where_it_stopped(cluster, tmp_path, capsys):
    path, out = _write(tmp_path, GRID + "gamma2 = { grid = [0.5, 1.0] }\n"), tmp_path / "out"
    argv = ["na2014", "--space", str(path), "--out", str(out), "--address", cluster.address,
            "--no-figures"]
    assert sweep.main(argv, callbacks=[InterruptAtFirstEnd()]) == 130
    first = {r["trial"]: r for r in _rows(out)}
    ended = [t for t, r in first.items() if r["status"] == "done"]
    assert 1 <= len(ended) < 4 and {r["status"] for r in first.values()} == {"done",
                                                                              "interrupted"}
    assert "--resume" in capsys.readouterr().err
    assert sweep.main(argv + ["--resume"]) == 0
    rows = _rows(out)
    assert [r["status"] for r in rows] == ["done"] * 4
    for r in rows:
        if r["trial"] in ended:  # not run again
            assert r["pid"] == first[r["trial"]]["pid"] and r["retries"] == 0
        _same_figures(r, direct(r["gamma1"], r["gamma2"]))
    best = min(rows, key=lambda r: r["e_rms_last_5s"])
    assert (out / "best.json").exists() and best["trial"] in capsys.readouterr().out


def _rows(out):
    import json

    return json.loads((out / "trials.json").read_text())
