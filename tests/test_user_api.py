"""What an outside user meets: threads, partial results, reuse, filter start, excitation reports."""

import json
import os
import subprocess
import sys
import warnings

import pytest
import torch

import torchadp as ta
from experiments import na2014 as experiment
from models import na2014
from problems import C_TRUE, paper_setup
from torchadp.bases import Custom
from test_reliability import FaultyPlant, loop_for, step_call


class ThreadSpy:
    """The paper's plant, noting torch's thread count at every call."""

    def __init__(self):
        self.seen = set()

    def __call__(self, x, u):
        self.seen.add(torch.get_num_threads())
        return na2014.dynamics(x, u)


@pytest.fixture
def two_threads():
    old = torch.get_num_threads()
    torch.set_num_threads(2)
    yield
    torch.set_num_threads(old)


@pytest.mark.parametrize("batch,threads,during", [(1, "auto", 1), (2048, "auto", 2), (1, 2, 2),
                                                  (1, None, 2), (4, 1, 1)])
def test_loop_sets_the_thread_count_and_restores_it(two_threads, batch, threads, during):
    spy = ThreadSpy()
    loop_for(spy, batch_size=batch, T=0.01, threads=threads).run()
    assert spy.seen == {during}
    assert torch.get_num_threads() == 2


def test_thread_count_is_restored_after_a_divergence(two_threads):
    with pytest.raises(ta.Divergence):
        loop_for(FaultyPlant(step_call(5)), T=0.01).run()
    assert torch.get_num_threads() == 2


@pytest.mark.parametrize("threads,batch,cores,tiles", [
    ("auto", 1024, 2, 2), ("auto", 4096, 16, 8), ("auto", 1023, 2, 1), ("auto", 200, 2, 1),
    ("auto", 3000, 3, 3), ("auto", 2050, 4, 2),
    (3, 1024, 2, 2), (4, 2, 2, 2), (None, 1024, 2, 1), (1, 1024, 2, 1)])
def test_compiled_chunk_tiles_are_chosen_by_batch_and_cores(monkeypatch, threads, batch, cores,
                                                            tiles):
    from torchadp.utils import threads as _threads

    monkeypatch.setattr(_threads.os, "sched_getaffinity", lambda pid: set(range(cores)),
                        raising=False)
    assert _threads.tiles(threads, batch) == tiles
    assert batch % tiles == 0


def test_calls_in_parallel_give_their_results_in_order_and_raise_after_all_ended():
    import threading
    import time

    from torchadp.utils import threads as _threads

    assert _threads.in_parallel([lambda: 1, lambda: 2, lambda: 3]) == [1, 2, 3]
    # each call in a thread of its own (a compiled graph's small outputs are its thread's),
    # the first in this one, the others in threads kept for later calls
    ran = _threads.in_parallel([threading.get_ident] * 3)
    assert ran[0] == threading.get_ident() and len(set(ran)) == 3
    assert _threads.in_parallel([threading.get_ident] * 3) == ran
    ended = []

    def slow():
        time.sleep(0.05)
        ended.append(threading.get_ident())

    def fails():
        raise KeyError("in a thread")

    with pytest.raises(KeyError, match="in a thread"):
        _threads.in_parallel([slow, fails, slow])
    assert len(ended) == 2  # both had ended when the error came


def test_bad_thread_count_is_refused():
    with pytest.raises(ValueError, match="threads must be 'auto', None or a positive integer"):
        loop_for(na2014.dynamics, T=0.01, threads=0)


@pytest.mark.parametrize("record_every,samples", [(1, 300), (7, 43)])
def test_divergence_gives_back_the_trajectory_up_to_the_last_good_step(record_every, samples):
    loop = ta.OnlineLoop(FaultyPlant(step_call(300)), *paper_setup(), [0.0, 0.0], 0.5, 1e-3,
                         na2014.reference, critic_gate=0.05, record_every=record_every)
    with pytest.raises(ta.Divergence) as info:
        loop.run()
    tr = info.value.trajectory
    assert tr.x.shape[0] == samples and tr.t.shape[0] == samples
    assert tr.steps == 299 and tr.t[-1] == pytest.approx((samples - 1) * record_every * 1e-3)
    clean = ta.OnlineLoop(na2014.dynamics, *paper_setup(), [0.0, 0.0], 0.5, 1e-3,
                          na2014.reference, critic_gate=0.05, record_every=record_every).run()
    for name in ("x", "u", "C_hat", "W_hat", "excitation_identifier"):
        assert torch.equal(getattr(tr, name), getattr(clean, name)[:samples])


def test_divergence_at_the_first_sample_gives_an_empty_trajectory():
    loop = loop_for(na2014.dynamics, T=0.01, guard=ta.FaultGuard(weight_bound=1e-3))
    controller = loop.controller
    controller.critic.W_hat.fill_(1.0)  # out of bound from the start
    with pytest.raises(ta.Divergence) as info:
        loop.run()
    assert info.value.step == 0 and info.value.trajectory.x.shape[0] == 0


def test_cli_writes_the_summary_of_a_diverged_run(tmp_path):
    # C_hat[2, 1] overshoots its true 1.0 to about 1.09 near t = 1 s
    code = experiment.main(["--T", "2", "--weight-bound", "1.05", "--out", str(tmp_path),
                            "--no-figures", "--checkpoint-every", "0"])
    assert code == 1
    summary = json.loads((tmp_path / "summary.json").read_text())
    div = summary["divergence"]
    assert div["signal"] == "C_hat" and div["run"] == 0 and 0.5 < div["time"] < 1.5
    assert summary["steps"] == div["step"] - 1
    assert summary["simulated_s"] == pytest.approx((div["step"] - 1) // 10 * 0.01)
    assert len(summary["C_hat"]) == 3 and summary["e_rms_last_5s"] > 0


def test_summary_records_the_thread_count(tmp_path):
    assert experiment.main(["--T", "0.01", "--threads", "1", "--out", str(tmp_path),
                            "--no-figures"]) == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["threads"] == 1 and summary["settings"]["threads"] == 1


def test_installed_experiment_runs_from_another_directory(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    proc = subprocess.run([sys.executable, "-m", "experiments.na2014", "--T", "0.01",
                           "--no-figures", "--out", "here"], cwd=tmp_path, env=env,
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert json.loads((tmp_path / "here" / "summary.json").read_text())["steps"] == 10


def _identify(filter_start, T=1.0):
    ident = ta.Identifier(na2014.A, na2014.B, na2014.regressor(), k=1e-3,
                          filter_start=filter_start)
    critic = ta.Critic(na2014.critic_basis(), na2014.B, na2014.Q, na2014.R, W0=[1.0, 1.0, 1.0])
    law = ta.ParameterEstimationError([ident.C_hat], gain=350.0)
    tr = ta.simulate(na2014.dynamics, ta.TrackingController(ident, critic), law, None,
                     [0.5, -0.5], T, 1e-3, na2014.reference, record_every=1)
    return (tr.C_hat[:, 0] - C_TRUE()).flatten(1).norm(dim=1)


def test_literal_zero_filter_start_puts_the_x0_over_k_spike_into_the_law():
    start_error = C_TRUE().norm()  # C_hat(0) = 0
    literal, default = _identify("zero"), _identify("sample")
    # the spike exp(-t/k) x(0)/k is taken for data: C_hat runs away from C at once
    assert literal[:100].max() > 3 * start_error
    # started at the sample, the error never grows beyond where it began
    assert default.max() <= start_error + 1e-12


def test_literal_filtered_derivative_is_x_minus_xf_over_k():
    ident = ta.Identifier(na2014.A, na2014.B, na2014.regressor(), k=1e-3, filter_start="zero")
    ident.start(torch.tensor([[0.5, -0.5]]))
    ident.update(torch.tensor([[0.51, -0.49]]), torch.tensor([[0.2]]), 1e-3)
    _, y = ident.regression()
    expected = (ident.x - ident.x_f) / 1e-3 - ident.x_f @ ident.A.mT - ident.u_f @ ident.B.mT
    torch.testing.assert_close(y, expected, rtol=0, atol=0)
    assert y.abs().max() > 100  # about x(0)/k e^{-dt/k}
    with pytest.raises(ValueError, match="filter_start must be 'sample' or 'zero'"):
        ta.Identifier(na2014.A, na2014.B, na2014.regressor(), k=1e-3, filter_start="one")


def _paper_run(controller, id_law, critic_law, **options):
    return ta.simulate(na2014.dynamics, controller, id_law, critic_law, [0.0, 0.0], 0.2, 1e-3,
                       na2014.reference, critic_gate=0.05, **options)


def test_second_run_on_used_modules_warns_and_reset_gives_a_fresh_run():
    controller, id_law, critic_law = paper_setup()
    first = _paper_run(controller, id_law, critic_law)
    with pytest.warns(UserWarning, match=r"identifier_law's P, Q.*C_hat \(not C0\).*reset\(\)"):
        _paper_run(controller, id_law, critic_law)
    controller.reset()
    id_law.reset()
    critic_law.reset()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        again = _paper_run(controller, id_law, critic_law)
    assert torch.equal(again.C_hat, first.C_hat) and torch.equal(again.x, first.x)


def test_carry_over_continues_without_a_warning():
    controller, id_law, critic_law = paper_setup()
    _paper_run(controller, id_law, critic_law)
    learnt = controller.identifier.C_hat.clone()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        tr = _paper_run(controller, id_law, critic_law, carry_over=True)
    # the second run starts where the first ended (its first sample already moved it a little),
    # not from C0 = 0, about 0.9 away
    assert (tr.C_hat[0] - learnt).abs().max() < 1e-2 < learnt.abs().max()


def test_fresh_laws_on_learnt_modules_still_warn():
    controller, id_law, critic_law = paper_setup()
    _paper_run(controller, id_law, critic_law)
    fresh = [ta.ParameterEstimationError([p], gain=1.0) for p in
             (controller.identifier.C_hat, controller.critic.W_hat)]
    with pytest.warns(UserWarning, match=r"C_hat \(not C0\)") as record:
        _paper_run(controller, *fresh)
    assert "P, Q" not in str(record[0].message)


class _ScaledRegressor(Custom):
    """The paper's regressor times ``scale``: the same plant with ``C / scale``."""

    def __init__(self, scale):
        f = na2014.regressor()
        super().__init__(lambda x: scale * f(x), n_inputs=2, names=f.feature_names())


def test_relative_excitation_watch_does_not_depend_on_the_regressor_size():
    # a regressor 1e-4 times the paper's: lambda_min(P1) is 1e-8 times smaller (below
    # 1e-9 throughout), yet the identifier converges as well as with the paper's own
    reports = {}
    for relative in (False, True):
        ident = ta.Identifier(na2014.A, na2014.B, _ScaledRegressor(1e-4), k=1e-3)
        critic = ta.Critic(na2014.critic_basis(), na2014.B, na2014.Q, na2014.R,
                           W0=[1.0, 1.0, 1.0])
        law = ta.ParameterEstimationError([ident.C_hat], gain=350.0 * 1e8)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            tr = ta.simulate(na2014.dynamics, ta.TrackingController(ident, critic), law, None,
                             [0.0, 0.0], 3.0, 1e-3, na2014.reference,
                             excitation_watch=ta.ExcitationWatch(relative=relative))
        reports[relative] = [w for w in caught if issubclass(w.category, ta.ExcitationWarning)]
        assert (tr.C_hat[-1, 0] * 1e-4 - C_TRUE()).abs().max() < 1e-4
    assert reports[False] and "lambda_min(P1) of the identifier" in str(reports[False][0].message)
    assert not reports[True]


def test_relative_watch_reports_data_that_stop():
    # the paper's plant, critic learning from t = 0: once the tracking error has died out,
    # Xi = 0 and P2 decays at the rate ell (10 here, to be quick) while staying well
    # conditioned; lambda_min / lambda_max would not notice, the watch does
    controller, id_law, _ = paper_setup()
    critic_law = ta.ParameterEstimationError([controller.critic.W_hat], gain=0.2, ell=10.0)
    with pytest.warns(ta.ExcitationWarning, match=r"lambda_min\(P2\) / \(its largest"):
        ta.simulate(na2014.dynamics, controller, id_law, critic_law, [0.0, 0.0], 4.0, 1e-3,
                    na2014.reference, excitation_watch=ta.ExcitationWatch(1e-6, window=0.5))
    lam, top = critic_law.eigenvalue_range()
    assert lam / top > 1e-3
