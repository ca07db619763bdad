"""Faults, loss of excitation, checkpoint and exact resume."""

import copy
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

import torchadp as ta
from experiments import na2014 as experiment
from models import na2014
from problems import paper_setup

ROOT = Path(__file__).resolve().parents[1]


class FaultyPlant:
    """The paper's plant, but at RK4 call ``at`` it returns ``value`` for ``runs``, or raises."""

    def __init__(self, at, value=float("nan"), runs=None, raises=None):
        self.calls, self.at, self.value, self.runs, self.raises = 0, at, value, runs, raises

    def __call__(self, x, u):
        self.calls += 1
        dx = na2014.dynamics(x, u)
        if self.calls == self.at:
            if self.raises is not None:
                raise self.raises
            dx = dx.clone()
            dx[slice(None) if self.runs is None else self.runs] = self.value
        return dx


def step_call(step):
    """The first RK4 stage of sample ``step`` (4 plant calls a step)."""
    return 4 * (step - 1) + 1


def loop_for(plant, batch_size=1, T=1.0, **options):
    controller, id_law, critic_law = paper_setup(batch_size=batch_size)
    return ta.OnlineLoop(plant, controller, id_law, critic_law, [0.0, 0.0], T, 1e-3,
                         na2014.reference, critic_gate=0.05, record_every=1, **options)


def test_nan_stops_with_time_step_run_signal_flushed_log_and_checkpoint(tmp_path):
    log = ta.MemoryLogger()
    path = tmp_path / "ck.pt"
    loop = loop_for(FaultyPlant(step_call(500)), logger=log, checkpoint_path=path)
    with pytest.raises(ta.Divergence) as info:
        loop.run()
    err = info.value
    assert (err.step, err.run, err.signal) == (500, 0, "state")
    assert err.time == pytest.approx(0.5)
    for text in ("non-finite state", "t = 0.5 s", "step 500", "run 0", str(path)):
        assert text in str(err)
    assert log.flushed >= 1
    state = torch.load(path, weights_only=True)
    assert state["step"] == 499
    assert torch.isfinite(state["x"]).all()
    # the checkpoint is the uninterrupted run's state at step 499
    clean = loop_for(na2014.dynamics, T=0.499).run()
    assert torch.equal(state["x"], clean.x[-1])
    assert torch.equal(state["controller"]["identifier.C_hat"], clean.C_hat[-1])


def test_out_of_bound_weight_is_a_fault():
    # C_hat[2, 1] overshoots its true 1.0 to about 1.09 near t = 1 s (the figure's transient)
    loop = loop_for(na2014.dynamics, T=2.0, guard=ta.FaultGuard(weight_bound=1.05))
    with pytest.raises(ta.Divergence, match="out-of-bound C_hat") as info:
        loop.run()
    assert info.value.signal == "C_hat" and info.value.checkpoint is None


def test_mask_freezes_the_faulty_run_and_the_others_go_on():
    log = ta.MemoryLogger()
    loop = loop_for(FaultyPlant(step_call(300), runs=[1]), batch_size=3,
                    guard=ta.FaultGuard(on_fault="mask"), logger=log)
    with pytest.warns(RuntimeWarning, match="masked: non-finite state .* step 300, run 1"):
        tr = loop.run()
    assert list(tr.extra["masked"]) == [1] and tr.extra["masked"][1][:2] == (300, 0.3)
    assert torch.isfinite(tr.x).all() and torch.isfinite(tr.C_hat).all()
    # frozen at step 299 from then on
    assert torch.equal(tr.C_hat[-1, 1], tr.C_hat[299, 1])
    assert torch.equal(tr.x[-1, 1], tr.x[299, 1])
    # the other runs are those of a batch without the fault
    clean = loop_for(na2014.dynamics, batch_size=3).run()
    for b in (0, 2):
        torch.testing.assert_close(tr.C_hat[:, b], clean.C_hat[:, b], rtol=0, atol=1e-12)
    assert [tag for _, tag, _ in log.events].count("events/masked_run") == 1


def test_loss_of_excitation_is_reported():
    log = ta.MemoryLogger()
    loop = loop_for(na2014.dynamics, T=3.0, logger=log,
                    excitation_watch=ta.ExcitationWatch(threshold=1e-3, window=0.5,
                                                        relative=False))
    with pytest.warns(ta.ExcitationWarning, match=r"lambda_min\(P2\) of the critic"):
        loop.run()
    assert any(tag == "events/loss_of_excitation_P2" for _, tag, _ in log.events)
    quiet = loop_for(na2014.dynamics, T=0.3,
                     excitation_watch=ta.ExcitationWatch(threshold=1e-30, window=0.1))
    with warnings_as_errors():
        quiet.run()


def test_the_excitation_monitor_reports_each_episode_once_at_the_sample_its_window_ends():
    from torchadp.monitor.guard import ExcitationMonitor

    # dt 0.1 s, window 0.3 s; run 0 low from step 1 on, run 1 low over steps 3-6 and 8-9,
    # run 2 never: run 0 is due at step 4 (0.4 - 0.1 >= 0.3), run 1 at step 6, in the
    # second call, its episode carried over the calls (and over a checkpoint between them)
    low = torch.tensor([[0, 1, 1, 1, 1, 1, 1, 1, 1, 1], [0, 0, 0, 1, 1, 1, 1, 0, 1, 1],
                        [0] * 10], dtype=torch.bool).T
    lam = torch.where(low, 0.5, 2.0)
    watch = ta.ExcitationWatch(threshold=1.0, window=0.3, relative=False)
    monitor = ExcitationMonitor(watch, 3, lam)
    first = monitor.update(list(range(5)), 0.1, {"P1": (lam[:5], lam[:5]), "P2": None})
    resumed = ExcitationMonitor(watch, 3, lam)
    resumed.load_state_dict(monitor.state_dict())
    assert resumed.state_dict()["low_since"]["P1"] == [0.1, 0.30000000000000004, None]
    later = resumed.update(list(range(5, 10)), 0.1, {"P1": (lam[5:], lam[5:]), "P2": None})
    assert [(name, step, runs) for name, step, runs, _ in first + later] == [
        ("P1", 4, [0]), ("P1", 6, [1])]
    assert resumed.state_dict()["low_since"]["P1"] == [0.1, 0.8, None]
    assert resumed.state_dict()["reported"]["P1"] == [True, False, False]
    assert "at t = 0.600 s, runs [1]" in later[0][3]


class warnings_as_errors:
    def __enter__(self):
        import warnings
        self._ctx = warnings.catch_warnings()
        self._ctx.__enter__()
        warnings.simplefilter("error", ta.ExcitationWarning)

    def __exit__(self, *exc):
        return self._ctx.__exit__(*exc)


def _state_tensors(loop):
    state = loop.state_dict()
    out = {}

    def walk(prefix, value):
        if isinstance(value, torch.Tensor):
            out[prefix] = value
        elif isinstance(value, dict):
            for k, v in value.items():
                walk(f"{prefix}/{k}", v)
        elif isinstance(value, (list, tuple)):
            for k, v in enumerate(value):
                walk(f"{prefix}/{k}", v)

    walk("", {k: v for k, v in state.items() if k not in ("wall_s", "metadata")})
    return out


def test_interrupted_and_resumed_run_equals_the_uninterrupted_one_bit_for_bit(tmp_path):
    """7 s noise run of the experiment (noise for 1 s), interrupted mid-step at 5.5 s, resumed.

    Its policy improvements are taken at 5 and 7 s: one before the interruption, one after.
    """
    # eager: the plant is called, and interrupted, step by step
    settings = dict(experiment.DEFAULTS, scenario="noise", noise=0.1, noise_until=1.0,
                    checkpoint_every=1.0, compile="off", T=7.0)
    whole = experiment.build(settings)
    taken = [h["t"] for h in whole.run().extra["improvements"] if h["taken"][0]]

    path = tmp_path / "checkpoint.pt"
    first = experiment.build(settings, checkpoint_path=path)
    first.plant = FaultyPlant(step_call(5_500) + 2, raises=KeyboardInterrupt)  # mid-step
    with pytest.raises(KeyboardInterrupt):
        first.run()
    state = torch.load(path, weights_only=True)
    assert state["step"] == 5_499
    # the records taken, every 10th sample from 0: not the room kept for the rest of the run
    assert state["trajectory"]["x"].shape == (550, 1, 2)
    second = experiment.build(state["metadata"]["settings"], checkpoint_path=path)
    second.load_state_dict(state)
    second.run()

    assert taken == [5.0, 7.0]
    a, b = _state_tensors(whole), _state_tensors(second)
    assert a.keys() == b.keys() and len(a) > 20
    for key in a:
        assert torch.equal(a[key], b[key]), key


def test_resumed_tensorboard_curves_have_no_gap_and_no_duplicate(tmp_path):
    pytest.importorskip("tensorboard")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    ck = tmp_path / "ck.pt"
    logger = ta.TensorBoardLogger(tmp_path / "tb")
    # a hard crash at 0.73 s: nothing saved since the periodic checkpoint at 0.6 s,
    # but the logger has written steps 650 and 700 already
    loop = loop_for(FaultyPlant(step_call(730), raises=MemoryError), logger=logger,
                    log_every=50, checkpoint_path=ck, checkpoint_every=0.2)
    with pytest.raises(MemoryError):
        loop.run()
    logger.finalize()
    state = torch.load(ck, weights_only=True)
    assert state["step"] == 600
    logger = ta.TensorBoardLogger(tmp_path / "tb", purge_step=state["step"] + 1)
    resumed = loop_for(na2014.dynamics, logger=logger, log_every=50, checkpoint_path=ck)
    resumed.load_state_dict(state)
    resumed.run()
    logger.finalize()
    acc = EventAccumulator(str(tmp_path / "tb"))
    acc.Reload()
    steps = [e.step for e in acc.Scalars("W_hat/0")]
    assert steps == list(range(0, 1001, 50))


def test_killed_while_saving_leaves_the_previous_checkpoint_loadable(tmp_path):
    path = tmp_path / "ck.pt"
    script = (
        "import sys, torch, torchadp as ta\n"
        f"ta.save_atomic({{'step': 1, 'x': torch.ones(3)}}, {str(path)!r})\n"
        "print('first saved', flush=True)\n"
        f"ta.save_atomic({{'step': 2, 'x': torch.ones(60_000_000)}}, {str(path)!r})\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", script], cwd=ROOT, stdout=subprocess.PIPE,
                            text=True)
    assert proc.stdout.readline().strip() == "first saved"
    deadline = time.time() + 30
    while not list(tmp_path.glob(".ck.pt.*.tmp")):
        assert time.time() < deadline and proc.poll() is None, "the second save never started"
        time.sleep(0.001)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    state = torch.load(path, weights_only=True)
    assert state["step"] == 1 and torch.equal(state["x"], torch.ones(3))
    # the next save clears what the killed one left behind
    ta.save_atomic({"step": 3}, path)
    assert not list(tmp_path.glob(".ck.pt.*.tmp"))
    assert torch.load(path, weights_only=True)["step"] == 3



def test_a_ctrl_c_while_saving_is_an_interrupt_and_leaves_the_previous_checkpoint(
        tmp_path, monkeypatch):
    path = tmp_path / "ck.pt"
    ta.save_atomic({"step": 1}, path)
    real = torch.save

    def interrupted(obj, fh):
        # what torch's zip writer does with a Ctrl-C inside its writes (seen on a 50 MB
        # checkpoint of the experiment): the interrupt, then its own error on closing
        real(obj, fh)
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt:
            raise RuntimeError("[enforce fail at inline_container.cc:672] . unexpected pos")

    monkeypatch.setattr(torch, "save", interrupted)
    with pytest.raises(KeyboardInterrupt):
        ta.save_atomic({"step": 2}, path)
    def failed(obj, fh):
        raise RuntimeError("disk full")

    monkeypatch.setattr(torch, "save", failed)
    with pytest.raises(RuntimeError, match="disk full"):  # any other failure is what it is
        ta.save_atomic({"step": 3}, path)
    assert torch.load(path, weights_only=True)["step"] == 1
    assert not list(tmp_path.glob(".ck.pt.*.tmp"))


def test_cli_checkpoints_and_resumes(tmp_path):
    run = lambda *flags: subprocess.run([sys.executable, "-m", "experiments.na2014", "--T", "0.6",
                                         "--no-figures", *flags], cwd=ROOT, capture_output=True,
                                        text=True)
    done = run("--out", str(tmp_path / "a"), "--checkpoint-every", "0.2")
    assert done.returncode == 0, done.stderr
    state = torch.load(tmp_path / "a" / "checkpoint.pt", weights_only=True)
    assert state["step"] == 600
    again = run("--resume", str(tmp_path / "a" / "checkpoint.pt"))
    assert again.returncode == 0, again.stderr
    bad = run("--resume", str(tmp_path / "nope.pt"))
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1


def test_cli_interrupt_saves_and_resume_finishes_the_run(tmp_path):
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "experiments.na2014", "--T", "4", "--no-figures", "--out",
           str(out), "--checkpoint-every", "0.5", "--compile", "off"]
    # a shell starts background jobs with SIGINT ignored, and Python then installs no handler:
    # give the run the default disposition, whatever started the tests
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.time() + 120
    while not (out / "checkpoint.pt").exists():  # the first periodic save: the loop is running
        assert time.time() < deadline and proc.poll() is None, "the run never started"
        time.sleep(0.02)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130
    assert "resume with --resume" in err.strip().splitlines()[-1] and "Traceback" not in err
    state = torch.load(out / "checkpoint.pt", weights_only=True)
    assert 500 <= state["step"] < 4_000
    done = subprocess.run([sys.executable, "-m", "experiments.na2014", "--resume",
                           str(out / "checkpoint.pt"), "--no-figures"], cwd=ROOT,
                          capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert '"steps": 4000' in (out / "summary.json").read_text()


def test_a_resumed_loggers_purge_hides_neither_its_events_nor_its_writers(tmp_path):
    """The purge of the interrupted run's later events is the logger's file's; the writer's
    file (torch's SummaryWriter, for what the logger does not write) sorts after it."""
    pytest.importorskip("tensorboard")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    first = ta.TensorBoardLogger(tmp_path)
    for step in (0, 10, 20):
        first.log_metrics({"a": 1.0}, step)
        first.writer.add_scalar("b", 1.0, step)
    first.finalize()
    resumed = ta.TensorBoardLogger(tmp_path, purge_step=11)  # from a checkpoint at step 10
    resumed.writer.add_scalar("b", 2.0, 20)
    resumed.log_metrics({"a": 2.0}, 20)
    resumed.finalize()
    acc = EventAccumulator(str(tmp_path))
    acc.Reload()
    for tag in ("a", "b"):
        assert [(e.step, e.value) for e in acc.Scalars(tag)] == [(0, 1.0), (10, 1.0), (20, 2.0)]


def test_a_resumed_tensorboard_file_sorts_after_the_interrupted_one(tmp_path):
    """TensorBoard reads event files in name order: second made, then the process's counter
    (10 sorts before 9), so a resumed file is made in a later second than those before it."""
    pytest.importorskip("tensorboard")
    ta.TensorBoardLogger(tmp_path).finalize()
    ta.TensorBoardLogger(tmp_path, purge_step=5).finalize()
    # fields: events.out.tfevents.<second>.<host>.<pid>.<counter>; in the order made
    first, resumed = sorted((f.name.split(".") for f in tmp_path.glob("events.out.tfevents.*")),
                            key=lambda fields: int(fields[-1]))
    assert int(resumed[3]) > int(first[3])


def test_a_checkpoints_records_are_those_taken_and_its_shape_is_checked():
    settings = dict(experiment.DEFAULTS, scenario="noise-free", noise=0.0, compile="off", T=0.1)
    states = []
    loop = experiment.build(settings, callback_every=0.05,  # a copy: as a checkpoint holds it
                            callback=lambda lp: states.append(copy.deepcopy(lp.state_dict())))
    loop.run()
    state = states[0]  # at 0.05 s of 0.1
    assert state["step"] == 50 and state["trajectory"]["x"].shape == (6, 1, 2)  # 0, 10, .., 50
    full = dict(state, trajectory={k: v.clone() for k, v in loop.recorder.state_dict().items()})
    for saved in (state, full):  # the records taken; all the run's, as checkpoints held before
        again = experiment.build(settings)
        again.load_state_dict(saved)
        again.run()
        assert torch.equal(again.rec.x, loop.rec.x) and torch.equal(again.rec.W_hat, loop.rec.W_hat)
    for changes, room in (({"batch": 2}, "11, 2, 2"), ({"T": 0.2}, "21, 1, 2")):
        other = experiment.build(dict(settings, **changes))
        with pytest.raises(ValueError, match=rf"checkpoint holds a run of shape \(11, 1, 2\) but "
                                             rf"this loop records \({room}\)"):
            other.load_state_dict(state)
