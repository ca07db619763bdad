"""The online loop: integration order, batching, logging, the paper's scenarios (reduced)."""

import math
import os
import subprocess
import sys

import pytest
import torch

import torchadp as ta
from models import na2014
from problems import C_TRUE, paper_setup
from torchadp.runtime.step import rk4_step


def test_rk4_is_fourth_order():
    """x' = -x + u, u held: x(t) = u + (x0 - u) exp(-t)."""
    plant = lambda x, u: -x + u
    errors = []
    for dt in (0.05, 0.025):
        x, u = torch.tensor([[1.0]]), torch.tensor([[0.5]])
        for _ in range(round(1.0 / dt)):
            x = rk4_step(plant, x, u, dt)
        errors.append(abs(x.item() - (0.5 + 0.5 * math.exp(-1.0))))
    assert errors[0] / errors[1] == pytest.approx(16.0, rel=0.05)


def test_batch_equals_runs_one_by_one():
    x0 = torch.tensor([[0.0, 0.0], [0.3, -0.2], [-0.5, 0.4]])
    controller, id_law, critic_law = paper_setup(batch_size=3)
    batch = ta.simulate(na2014.dynamics, controller, id_law, critic_law, x0, 1.0, 1e-3,
                        na2014.reference)
    for b in range(3):
        controller, id_law, critic_law = paper_setup()
        one = ta.simulate(na2014.dynamics, controller, id_law, critic_law, x0[b], 1.0, 1e-3,
                          na2014.reference)
        torch.testing.assert_close(batch.C_hat[:, b], one.C_hat[:, 0], rtol=1e-9, atol=1e-11)
        torch.testing.assert_close(batch.W_hat[:, b], one.W_hat[:, 0], rtol=1e-9, atol=1e-11)
        torch.testing.assert_close(batch.x[:, b], one.x[:, 0], rtol=1e-9, atol=1e-11)


def test_logger_receives_every_signal_of_the_figures():
    controller, id_law, critic_law = paper_setup()
    log = ta.MemoryLogger()
    truth = {"C": C_TRUE(), "W": torch.tensor(na2014.W_STAR)}
    ta.simulate(na2014.dynamics, controller, id_law, critic_law, [0.0, 0.0], 0.5, 1e-3,
                na2014.reference, logger=log, log_every=50, truth=truth)
    tags = set(log.history)
    for i in range(3):
        for j in range(2):
            assert {f"C_hat/{i}_{j}", f"C_true/{i}_{j}"} <= tags
        assert {f"W_hat/{i}", f"W_true/{i}"} <= tags
    for name in ("x0", "x1", "xd0", "xd1", "e0", "e1", "u0"):
        assert f"signals/{name}" in tags
    assert {"excitation/lambda_min_P1", "excitation/log10_lambda_min_P2"} <= tags
    steps = list(range(0, 501, 50))
    assert [s for s, _ in log.history["W_hat/2"]] == steps
    assert log.history["C_true/2_1"] == [(s, 1.0) for s in steps]  # a line across the run
    beside = log.besides["truth"].history  # the truth as a run of its own, the estimates' tags
    assert beside["C_hat/2_1"] == [(s, 1.0) for s in steps] and "W_hat/2" in beside
    assert log.history["time_s"] == [(s, pytest.approx(s * 1e-3)) for s in steps]
    lam = log.history["excitation/lambda_min_P1"][3][1]
    assert log.history["excitation/log10_lambda_min_P1"][3][1] == pytest.approx(math.log10(lam))
    assert log.charts["identifier C[2,1] (C_true: the truth)"] == ["C_hat/2_1", "C_true/2_1"]


def test_a_large_estimate_is_charted_as_its_norm():
    """A regressor of 70 features (140 entries of C_hat > ENTRY_CHARTS_MAX): one chart of
    ||C_hat||_F, the convergence charts kept, the critic's three weights still one by one."""
    from torchadp.bases import Polynomial, RandomFourier
    from torchadp.monitor import charts

    regressor = Polynomial(2, 1) + RandomFourier(2, 68, seed=0)
    ident = ta.Identifier(na2014.A, na2014.B, regressor.double(), k=1e-3)
    critic = ta.Critic(na2014.critic_basis(), na2014.B, na2014.Q, na2014.R, W0=[1.0, 1.0, 1.0])
    controller = ta.TrackingController(ident, critic)
    log = ta.MemoryLogger()
    ta.simulate(na2014.dynamics, controller, ta.ParameterEstimationError([ident.C_hat], 350.0),
                ta.ParameterEstimationError([critic.W_hat], 1.0), [0.0, 0.0], 0.2, 1e-3,
                na2014.reference, logger=log, log_every=50)
    assert 70 * 2 > charts.ENTRY_CHARTS_MAX
    assert not [t for t in log.history if t.startswith("C_hat/")]
    norms = dict(log.history["estimates/norm_C_hat"])
    torch.testing.assert_close(norms[200], float(ident.C_hat.detach()[0].norm()))
    assert log.charts["identifier ||C_hat||_F"] == ["estimates/norm_C_hat"]
    assert "W_hat/2" in log.history and "critic W[2] (W_true: the truth)" in log.charts
    assert any(title.startswith("convergence:") for title in log.charts)


def test_tensorboard_events_hold_the_scalars_and_hparams(tmp_path):
    pytest.importorskip("tensorboard")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    controller, id_law, critic_law = paper_setup()
    logger = ta.TensorBoardLogger(tmp_path)
    ta.simulate(na2014.dynamics, controller, id_law, critic_law, [0.0, 0.0], 0.3, 1e-3,
                na2014.reference, logger=logger, log_every=100)
    logger.log_hyperparams({"gamma1": 350.0, "scenario": "noise-free"}, {"final/c_err": 0.5})
    logger.log_event("events/loss_of_excitation_P2", "lost it", step=200)
    logger.finalize()
    acc = EventAccumulator(str(tmp_path))
    acc.Reload()
    assert "C_hat/2_1" in acc.Tags()["scalars"]
    steps = [e.step for e in acc.Scalars("W_hat/0")]
    assert steps == [0, 100, 200, 300]
    assert "_hparams_/experiment" in acc.Tags()["tensors"] or any(
        "hparams" in t for t in acc.summary_metadata)
    text = acc.Tensors("events/loss_of_excitation_P2/text_summary")
    assert [e.step for e in text] == [200]



def test_the_loggers_events_import_neither_tensorboards_writer_nor_boto3(tmp_path):
    # torch's SummaryWriter imports most of tensorboard (0.15-0.2 s), and tensorboard's file
    # layer boto3 (0.3-0.4 s) and fsspec (0.09 s) where it can: the logger's own events need
    # tensorboard's protocol buffers only; its `writer` (torch's) is made without boto3
    pytest.importorskip("tensorboard")
    import importlib.util

    present = [name for name in ("boto3", "fsspec") if importlib.util.find_spec(name)]
    code = ("import sys, torchadp as ta; lg = ta.TensorBoardLogger(sys.argv[1]); "
            "lg.log_metrics({'a': 1.0}, 0); lg.log_hyperparams({'g': 1.0}, {'m': 2.0}); "
            "lg.log_event('e', 't', 0); lg.group({'c': ['a']}); lg.finalize(); "
            "heavy = ('boto3', 'botocore', 'fsspec', 'torch.utils.tensorboard', "
            "'tensorboard.compat.tensorflow_stub', 'tensorboard.summary'); "
            "print(sorted(m for m in sys.modules if m.startswith(heavy))); "
            "w = ta.TensorBoardLogger(sys.argv[1] + '/w'); w.writer.add_scalar('b', 1.0); "
            "w.finalize(); import tensorboard.compat.tensorflow_stub.io.gfile as g; "
            "print(sorted(m for m in sys.modules "
            "if m.split('.')[0] in ('boto3', 'botocore', 'fsspec')), "
            "g.S3_ENABLED, g.FSSPEC_ENABLED); import importlib; "
            "print([importlib.import_module(n).__name__ for n in sys.argv[2:]])")
    out = subprocess.run([sys.executable, "-c", code, str(tmp_path), *present],
                         capture_output=True, text=True, timeout=120,
                         env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert out.returncode == 0, out.stderr
    assert out.stdout.split("\n")[:3] == ["[]", "[] False False", str(present)]
    assert len(list(tmp_path.glob("events.out.tfevents.*"))) == 1
    # the writer's file beside the logger's own
    assert sorted(f.name.endswith(".writer") for f in (tmp_path / "w").glob("events.*")) == [
        False, True]


def test_the_event_records_are_tensorboards_records():
    pytest.importorskip("tensorboard")
    import io
    import random

    from tensorboard.compat.tensorflow_stub.pywrap_tensorflow import masked_crc32c
    from tensorboard.summary.writer.record_writer import RecordWriter

    from torchadp.monitor import events as _events

    def masked(crc):  # TFRecord's mask of a CRC
        return (((crc >> 15) | (crc << 17)) + 0xA282EAD8) & 0xFFFFFFFF

    assert _events.masked_crc32c(b"123456789") == masked(0xE3069283)  # CRC-32C's check
    rng = random.Random(0)
    records = [bytes(rng.randrange(256) for _ in range(rng.randrange(300))) for _ in range(50)]
    assert [_events.masked_crc32c(r) for r in records] == [masked_crc32c(r) for r in records]
    theirs = io.BytesIO()
    writer = RecordWriter(theirs)
    for r in records + [b""]:
        writer.write(r)
    assert b"".join(_events.record(r) for r in records + [b""]) == theirs.getvalue()


def test_the_loggers_summaries_are_those_torchs_writer_makes():
    pytest.importorskip("tensorboard")
    from torch.utils.tensorboard import summary

    from torchadp.monitor import events as _events

    assert _events.scalars({"a/b": 1.5}) == summary.scalar("a/b", 1.5)
    assert _events.text("events/fault", "at 1.2 s") == summary.text("events/fault", "at 1.2 s")
    assert _events.custom_scalars({"torchadp": {"C[0,0]": ["^a$", "^b$"]}}) == \
        summary.custom_scalars({"torchadp": {"C[0,0]": ["Multiline", ["^a$", "^b$"]]}})
    params = {"gamma1": 350.0, "batch": 4, "compile": True, "scenario": "noise-free"}
    assert _events.hparams(params, {"final/c_err": 0.5}) == list(
        summary.hparams(params, {"final/c_err": 0.5}))


def test_tensorboard_events_are_held_until_a_write_with_their_wall_times(tmp_path):
    pytest.importorskip("tensorboard")
    import time

    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    def read(path):
        acc = EventAccumulator(str(path))
        acc.Reload()
        return acc

    with pytest.raises(ValueError, match="flush_secs must be a finite number >= 0"):
        ta.TensorBoardLogger(tmp_path, flush_secs=-1)
    logger = ta.TensorBoardLogger(tmp_path / "held", flush_secs=3600)
    logged = time.time()
    logger.log_metrics({"a": 1.0}, step=0)
    logger.log_event("events/note", "one", step=0)
    logger.log_metrics({"a": 2.0, "b": 3.0}, step=5)
    assert not list((tmp_path / "held").iterdir())  # nothing written, tensorboard not yet used
    time.sleep(0.05)
    logger.flush()
    acc = read(tmp_path / "held")
    assert [(e.step, e.value) for e in acc.Scalars("a")] == [(0, 1.0), (5, 2.0)]
    assert [(e.step, e.value) for e in acc.Scalars("b")] == [(5, 3.0)]
    # the time each was logged, not when it was written
    assert all(logged - 1e-3 <= e.wall_time < logged + 0.04 for e in acc.Scalars("a"))
    logger.finalize()

    at_once = ta.TensorBoardLogger(tmp_path / "at_once", flush_secs=0)
    at_once.log_metrics({"a": 4.0}, step=1)  # readable before any flush
    assert [(e.step, e.value) for e in read(tmp_path / "at_once").Scalars("a")] == [(1, 4.0)]
    at_once.finalize()

def test_noise_free_scenario_reduced():
    """Noise-free, defaults, 6 s: C_hat within 1% of C, settled by 3.5 s (the paper's figure)."""
    controller, id_law, critic_law = paper_setup()
    tr = ta.simulate(na2014.dynamics, controller, id_law, critic_law, [0.0, 0.0], 6.0, 1e-3,
                     na2014.reference, critic_gate=0.05)
    c_err = (tr.C_hat[:, 0] - C_TRUE()).flatten(1).norm(dim=1)
    assert c_err[-1] / C_TRUE().norm() < 1e-2
    settled = tr.t[c_err >= 0.05 * C_TRUE().norm()].max()
    assert settled <= 3.5
    assert tr.e[tr.t >= 5.0].norm(dim=-1).max() < 1e-2  # still decaying at 6 s
    assert tr.excitation_identifier[tr.t >= 0.5].min() > 0


def test_noise_scenario_reduced_every_seed_stable():
    """Noise until 2 s (instead of 4), 8 seeds at once: all converge once it is off."""
    B = 8
    controller, id_law, critic_law = paper_setup(batch_size=B)
    noise = ta.HeldUniformNoise(0.1, 1e-3, 2.0, (B, 2), seed=0)
    tr = ta.simulate(na2014.dynamics, controller, id_law, critic_law, [0.0, 0.0], 7.0, 1e-3,
                     na2014.reference, measurement_noise=noise, critic_gate=0.05)
    c_err = (tr.C_hat[-1] - C_TRUE()).flatten(1).norm(dim=1)
    assert (c_err < 0.05).all()
    e_rms = tr.e[tr.t >= 6.0].pow(2).sum(-1).mean(0).sqrt()
    assert (e_rms < 0.02).all()
    assert (tr.excitation_identifier[tr.t >= 0.5] > 0).all()
    assert torch.isfinite(tr.W_hat).all()


def test_halving_dt_changes_the_estimates_little():
    results = []
    for dt in (1e-3, 5e-4):
        controller, id_law, critic_law = paper_setup(gamma2=200.0)  # a critic that moves
        tr = ta.simulate(na2014.dynamics, controller, id_law, critic_law, [0.0, 0.0], 3.0, dt,
                         na2014.reference, critic_gate=0.05)
        results.append((tr.C_hat[-1], tr.W_hat[-1]))
    (C1, W1), (C2, W2) = results
    assert (W1 - torch.tensor([1.0, 1.0, 1.0])).abs().max() > 0.05  # the critic did move
    assert (C1 - C2).abs().max() < 1e-4
    assert (W1 - W2).abs().max() < 1e-2  # the acceptance tolerance


def test_measurement_noise_realisation_does_not_depend_on_dt():
    noise = ta.HeldUniformNoise([0.1, 0.2], 1e-3, 1.0, (3, 2), seed=4)
    assert torch.equal(noise(0.0105), noise(0.0100))
    assert not torch.equal(noise(0.0105), noise(0.0115))
    assert (noise(0.5).abs() <= torch.tensor([0.1, 0.2])).all()
    assert (noise(1.0) == 0).all()


BAD = [
    (dict(T=0.0), "T must be"),
    (dict(dt=float("nan")), "dt must be"),
    (dict(x0=[0.0, 0.0, 0.0]), "x0 must have shape"),
    (dict(record_every=0), "record_every"),
    (dict(critic_gate=-1.0), "critic_gate"),
    (dict(reference=lambda t: (torch.zeros(len(t), 3), torch.zeros(len(t), 3))),
     r"reference must be vectorised.*its xd has shape \(11, 3\)"),
    (dict(reference=lambda t: (torch.zeros(len(t), 2), torch.zeros(len(t) + 1, 2))),
     r"reference must be vectorised.*its xd_dot has shape \(12, 2\)"),
    (dict(reference=lambda t: (torch.full((2,), float(t)), torch.zeros(2))),
     r"reference must be vectorised over time.*t \+ dt/2.*ValueError: only one element"),
]


@pytest.mark.parametrize("change,message", BAD, ids=[m for _, m in BAD])
def test_bad_arguments_raise(change, message):
    controller, id_law, critic_law = paper_setup()
    kwargs = dict(x0=[0.0, 0.0], T=0.01, dt=1e-3, reference=na2014.reference)
    kwargs.update(change)
    with pytest.raises(ValueError, match=message):
        ta.simulate(na2014.dynamics, controller, id_law, critic_law, **kwargs)


def test_law_must_act_on_the_controllers_estimate():
    controller, id_law, critic_law = paper_setup()
    with pytest.raises(ValueError, match="identifier_law must be a law on"):
        ta.simulate(na2014.dynamics, controller, critic_law, None, [0.0, 0.0], 0.01, 1e-3,
                    na2014.reference)


@pytest.mark.compiled
def test_compiled_step_matches_eager():
    results = []
    for compile in (False, True):
        controller, id_law, critic_law = paper_setup(gamma2=5.0)
        tr = ta.simulate(na2014.dynamics, controller, id_law, critic_law, [0.2, -0.1], 0.05,
                         1e-3, na2014.reference, critic_gate=0.05, compile=compile)
        results.append(tr)
    eager, compiled = results
    for name in ("x", "u", "C_hat", "W_hat"):
        torch.testing.assert_close(getattr(compiled, name), getattr(eager, name),
                                   rtol=1e-9, atol=1e-12)


def test_probing_is_added_to_the_applied_control():
    probe = torch.tensor([[0.25]])
    results = []
    for probing in (None, lambda t: probe):
        controller, id_law, critic_law = paper_setup()
        results.append(ta.simulate(na2014.dynamics, controller, id_law, critic_law, [0.3, 0.1],
                                   0.01, 1e-3, na2014.reference, probing=probing))
    plain, probed = results
    torch.testing.assert_close(probed.u[0] - plain.u[0], probe, rtol=0, atol=1e-15)
    assert not torch.equal(probed.x[-1], plain.x[-1])


def test_what_the_loop_leaves_is_ordinary_tensors():
    """The loop runs under inference_mode; afterwards the laws and autograd still work."""
    controller, id_law, critic_law = paper_setup()
    loop = ta.OnlineLoop(na2014.dynamics, controller, id_law, critic_law, [0.0, 0.0], 0.05, 1e-3,
                         na2014.reference)
    loop.run()
    assert not torch.is_inference(loop.x) and not torch.is_inference(loop.u)
    for law in (id_law, critic_law):
        assert not any(torch.is_inference(v) for v in law.state[law.estimate].values()
                       if isinstance(v, torch.Tensor))
    id_law.step(*controller.identifier.regression(), 1e-3)
    loop.x.add_(1.0)
    e = torch.randn(1, 2, requires_grad=True)
    controller.critic.value(e).sum().backward()
    dV = controller.critic.basis.jacobian(e.detach())[0].T @ controller.critic.W_hat[0]
    torch.testing.assert_close(e.grad[0], dV)


def test_progress_bar_counts_every_step(capsys, monkeypatch):
    import tqdm

    seen = []
    real = tqdm.tqdm

    class Recording(real):
        def update(self, n=1):
            seen.append(n)
            return super().update(n)
    monkeypatch.setattr(tqdm, "tqdm", Recording)
    controller, id_law, critic_law = paper_setup()
    ta.simulate(na2014.dynamics, controller, id_law, critic_law, [0.0, 0.0], 0.5, 1e-3,
                na2014.reference, progress=True)
    assert sum(seen) == 500 and len(seen) >= 3
    with pytest.raises(ValueError, match="progress"):
        ta.OnlineLoop(na2014.dynamics, controller, id_law, critic_law, [0.0, 0.0], 0.5, 1e-3,
                      na2014.reference, progress="yes", carry_over=True)


def test_the_truth_free_convergence_charts_read_the_laws_own_numbers():
    controller, id_law, critic_law = paper_setup()
    logger = ta.MemoryLogger()
    C = torch.tensor(na2014.C_TRUE)
    ta.simulate(na2014.dynamics, controller, id_law, critic_law, [[0.5, -0.3]], 0.5, 1e-3,
                na2014.reference, logger=logger, log_every=50, truth={"C": C})
    last = {tag: points[-1] for tag, points in logger.history.items()}
    step = last["convergence/log10_identifier_error_bound"][0]
    assert step == 500
    assert last["convergence/log10_identifier_error_bound"][1] == pytest.approx(
        math.log10(id_law.error_bound().item()), abs=1e-9)  # Remark 3's bound, as the law has it
    C_hat = controller.identifier.C_hat.detach()[0]
    sample = id_law.state[id_law.estimate]["sample"][0]
    phi, y = sample[:3], sample[3:]
    residual = (y - phi @ C_hat).norm() / (y.norm() + phi.norm() * C_hat.norm())
    assert last["convergence/log10_identifier_residual"][1] == pytest.approx(
        math.log10(residual), abs=1e-9)
    assert last["truth/log10_relative_error_C"][1] == pytest.approx(
        math.log10((C_hat - C).norm() / C.norm()), abs=1e-9)
    hjb = [v for _, v in logger.history["convergence/log10_critic_hjb_residual"]]
    mean = [v for _, v in logger.history["convergence/log10_critic_hjb_residual_mean"]]
    window = [10 ** v for v in hjb[-20:]]  # 1 s of samples logged every 50 ms: all 11 of them
    assert mean[-1] == pytest.approx(math.log10(sum(window) / len(window)), abs=1e-9)
    assert all(-30 <= v <= 0 for v in hjb)  # relative residuals: at most 1
    charted = {tag for title, tags in logger.charts.items() if title.startswith("convergence")
               for tag in tags}
    assert charted == {t for t in logger.history if t.startswith("convergence/")}


def test_the_callback_sees_the_run_so_far_every_period_and_can_stop_it():
    controller, id_law, critic_law = paper_setup()
    seen = []

    def callback(loop):
        seen.append((loop.step, loop.time, loop.recorded()))
        if loop.time >= 0.5:
            raise StopIteration  # a user's stopping rule

    loop = ta.OnlineLoop(na2014.dynamics, controller, id_law, critic_law, [0.0, 0.0], 1.0,
                         1e-3, na2014.reference, callback=callback, callback_every=0.25)
    with pytest.raises(StopIteration):
        loop.run()
    assert [(s, t) for s, t, _ in seen] == [(250, 0.25), (500, 0.5)]
    whole = ta.simulate(na2014.dynamics, *paper_setup(), [0.0, 0.0], 1.0, 1e-3,
                        na2014.reference)
    for step, _, part in seen:  # the samples recorded up to the call, no more
        assert part.t.shape[0] == step // 10 + 1 and part.steps == step
        assert torch.equal(part.C_hat, whole.C_hat[:step // 10 + 1])
    loop.callback = None
    rest = loop.run()  # goes on from the sample it stopped at: the whole run
    assert torch.equal(rest.W_hat, whole.W_hat)
    with pytest.raises(ValueError, match="callback_every must be"):
        ta.OnlineLoop(na2014.dynamics, *paper_setup(), [0.0, 0.0], 1.0, 1e-3,
                      na2014.reference, callback=print, callback_every=0.0)
    with pytest.raises(ValueError, match="callback must be callable"):
        ta.OnlineLoop(na2014.dynamics, *paper_setup(), [0.0, 0.0], 1.0, 1e-3,
                      na2014.reference, callback=3)


def test_booked_samples_index_as_slices_where_evenly_spaced():
    from torchadp.runtime.recorder import index_of

    x = torch.arange(40.0).reshape(20, 2)
    for values in ([3], [0, 5, 10, 15], [2, 3, 4], [1, 2, 7], [4, 2]):
        index = index_of(values, x.device)
        evenly = len(values) == 1 or values == list(range(values[0], values[-1] + 1,
                                                           values[1] - values[0]))
        assert isinstance(index, slice) == evenly, values
        assert torch.equal(x[index], x[torch.tensor(values)]), values


def test_a_torch_older_than_the_compiled_paths_runs_auto_eagerly_and_refuses_compile_true(
        monkeypatch):
    from experiments import na2014 as experiment
    from torchadp import compile as compiling

    monkeypatch.setattr(compiling, "OLDEST_TORCH", (99, 0))
    settings = {**experiment.DEFAULTS, "scenario": "noise-free", "noise": 0.0, "critic": "law"}
    assert experiment.build(settings, compile="auto").runner is None  # 20,000 steps: eager
    with pytest.raises(ValueError, match=r"compile=True needs torch 99\.0 or newer"):
        experiment.build(settings, compile=True)
    with pytest.raises(ValueError, match=r"compile=True needs torch 99\.0 or newer"):
        loop = experiment.build(settings, compile=False)
        ta.SampledController(loop.controller, loop.identifier_law, None, 1e-3, na2014.reference,
                             compile=True)


@pytest.mark.parametrize("threads,records", [("auto", 5), (2, 4), (None, 3), ("auto", 1)])
def test_records_eigenvalue_ranges_shared_among_threads_are_the_ranges(threads, records):
    """A large excitation matrix's records are split among threads: the same ranges, in order."""
    from torchadp.optim.base import eigenvalue_range
    from torchadp.runtime.loop import SPLIT_RANGES_ABOVE, records_ranges

    g = torch.Generator().manual_seed(records)
    X = torch.randn(records, 2, SPLIT_RANGES_ABOVE + 1, 40, generator=g, dtype=torch.float64)
    P = X @ X.mT
    for got, want in zip(records_ranges(P, threads), eigenvalue_range(P)):
        assert got.shape == (records, 2) and torch.equal(got, want)
