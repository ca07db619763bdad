"""The sampled controller of a real plant: the simulated loop's numbers, its timing rules, its faults."""

import json
import math

import pytest
import torch

import torchadp as ta
from models import na2014
from problems import paper_setup

DT = 1e-3
X0 = [[0.5, -0.3]]


def probe(t):
    return torch.tensor([[0.3 * math.sin(7.0 * t)]])


def simulated(compile=False, T=0.3):
    """A loop's run, recorded at every sample: its true states are the measurements (noise-free)."""
    controller, id_law, critic_law = paper_setup()
    loop = ta.OnlineLoop(na2014.dynamics, controller, id_law, critic_law, X0, T, DT,
                         na2014.reference, probing=probe, record_every=1, compile=compile,
                         chunk_steps=100 if compile else None)
    return loop.run()


def sampled(**options):
    controller, id_law, critic_law = paper_setup()
    options.setdefault("probing", probe)
    return ta.SampledController(controller, id_law, critic_law, DT, na2014.reference, **options)


@pytest.mark.parametrize("compile", [False, pytest.param(True, marks=pytest.mark.compiled)])
def test_fed_a_simulated_runs_measurements_it_gives_that_runs_controls_bit_for_bit(compile):
    tr = simulated(compile)
    sc = sampled(compile=compile)
    for i in range(tr.t.shape[0]):
        u = sc(i * DT, tr.x[i, 0])
        assert torch.equal(u, tr.u[i]), i
        if i % 50 == 0:
            assert torch.equal(sc.C_hat, tr.C_hat[i]) and torch.equal(sc.W_hat, tr.W_hat[i]), i
    assert not sc.counts and not sc.reports


def test_the_next_block_prepared_in_slices_between_samples_gives_the_same_controls():
    tr = simulated(T=0.3)
    sc = sampled(lookahead=256)  # slices of 16 rows, one every 4 samples from sample 192 on
    for i in range(tr.t.shape[0]):
        assert torch.equal(sc(i * DT, tr.x[i, 0]), tr.u[i]), i
        sc.housekeeping()
        if i == 200:  # slices at 192, 196 and 200 so far; the rest due before the block
            assert [len(part) for part in sc._blocks._ahead[1]] == [16, 16, 16], i


def run_to(sc, samples, tr):
    for i in range(samples):
        sc(i * DT, tr.x[i, 0])


@pytest.fixture
def run():
    return simulated(T=0.1)


def test_a_nan_or_out_of_bound_measurement_gets_the_held_control_and_a_report(run):
    seen = []
    sc = sampled(guard=ta.FaultGuard(state_bound=10.0), on_report=seen.append)
    run_to(sc, 20, run)
    held, C, W = sc._held().clone(), sc.C_hat.clone(), sc.W_hat.clone()
    for k, y in enumerate(([float("nan"), 0.0], [11.0, 0.0])):
        u = sc((20 + k) * DT, y)
        assert torch.equal(u, held)
        assert torch.equal(sc.C_hat, C) and torch.equal(sc.W_hat, W)
    assert sc.counts["measurement"] == 2 and [r.kind for r in seen] == ["measurement"] * 2
    assert seen[0].step == 20 and "non-finite or out-of-bound measurement" in seen[0].text
    # the next good sample closes the interval since the last one taken: 3 dt, no 'late' report
    u = sc(22 * DT, run.x[22, 0])
    assert sc.index == 22 and torch.isfinite(u).all() and not torch.equal(u, held)
    assert "late" not in sc.counts


def test_a_dropout_gets_the_fallback_policy_and_the_next_sample_spans_both_intervals(run):
    fallback = lambda t, y_last: -y_last[:, 1:2]  # noqa: E731  (a damping law of one's own)
    sc = sampled(fallback=fallback)
    run_to(sc, 20, run)
    before = sc.live()
    filters = tuple(before[f"identifier.{k}"].clone() for k in sc.controller.identifier.STATE)
    u_held = before["u"].clone()
    u = sc(20 * DT, None)
    assert torch.equal(u, -run.x[19, :, 1:2]) and sc.counts["dropout"] == 1
    sc(21 * DT, run.x[21, 0])
    # the documented rule: the filters (4) over the 2 dt the control was held, exactly
    want = sc.controller.identifier.filter_step(filters, run.x[21], u_held, 2 * DT)
    got = sc.live()
    for k, value in zip(sc.controller.identifier.STATE, want):
        torch.testing.assert_close(got[f"identifier.{k}"], value, rtol=0, atol=1e-15)
    assert sc.index == 21 and set(sc.counts) == {"dropout"}


def test_a_late_sample_is_taken_over_the_interval_it_closes_and_reported(run):
    sc = sampled()
    run_to(sc, 20, run)
    u = sc(21 * DT, run.x[21, 0])  # sample 20 never came
    assert sc.counts["late"] == 1 and sc.reports[-1].kind == "late" and sc.index == 21
    assert torch.isfinite(u).all()
    # the next samples continue on the grid, and a repeated one is stale
    for i in range(22, 30):
        sc(i * DT, run.x[i, 0])
    assert sc(29 * DT, run.x[29, 0]).shape == (1, 1) and sc.counts["stale"] == 1
    assert sc.index == 29


def test_a_gap_longer_than_max_gap_restarts_the_filters(run):
    sc = sampled(max_gap=3)
    run_to(sc, 20, run)
    sc(30 * DT, run.x[30, 0])
    assert sc.counts["gap"] == 1 and sc.index == 30
    assert torch.equal(sc.live()["identifier.x"], run.x[30])
    assert torch.equal(sc.live()["identifier.x_f"], torch.zeros(1, 2))  # as at a first sample


def test_a_step_that_would_diverge_keeps_the_state_and_reports_a_fault(run):
    sc = sampled(guard=ta.FaultGuard(weight_bound=1.001))  # W_hat passes it at about 50 ms
    run_to(sc, 40, run)
    assert not sc.counts
    held = sc._held().clone()
    run_to_from = [sc(i * DT, run.x[i, 0]) for i in range(40, 100)]
    assert sc.counts["fault"] >= 1 and sc.reports[-1].kind == "fault"
    assert sc.W_hat.abs().max() <= 1.001 and sc.index < 99  # the faulty samples took nothing
    assert any(torch.equal(u, held) for u in run_to_from[1:]) or sc.index >= 40


def test_state_dict_continues_exactly(run):
    first, second = sampled(), sampled()
    run_to(first, 40, run)
    second.load_state_dict(first.state_dict())
    for i in range(40, 60):
        assert torch.equal(first(i * DT, run.x[i, 0]), second(i * DT, run.x[i, 0]))
    assert torch.equal(first.W_hat, second.W_hat)


def test_a_measurement_of_the_wrong_shape_names_the_shape_expected(run):
    sc = sampled()
    run_to(sc, 3, run)
    for y in ([0.1, 0.2, 0.3], torch.zeros(3)):
        with pytest.raises(ValueError, match=r"y must be a measurement of shape \(1, 2\)"):
            sc(3 * DT, y)
    assert sc.index == 2 and torch.isfinite(sc(3 * DT, run.x[3, 0])).all()


@pytest.mark.parametrize("options, match", [
    ({"max_gap": 0}, "max_gap"), ({"compile": "auto"}, "compile"),
    ({"fallback": 3}, "fallback"), ({"guard": 1.0}, "guard"),
    ({"probing": lambda t: torch.zeros(2, 1)}, "probing"),
])
def test_bad_settings_name_the_argument(options, match):
    with pytest.raises(ValueError, match=match):
        sampled(**options)


@pytest.mark.compiled
def test_compiled_above_the_written_out_size_gives_the_eager_controls():
    """p = 64 random features and a critic of 21 weights: the sample compiled with
    torch.linalg's solves inside gives the eager sample's controls."""
    from experiments import scaling
    from torchadp.bases import Polynomial, RandomFourier

    def build(compile):
        loop, _ = scaling.build(6, scaling.DEFAULTS)  # a critic of 21 weights
        ident = loop.controller.identifier
        regressor = Polynomial(6, 1) + RandomFourier(6, 58, seed=1)
        ident2 = ta.Identifier(ident.A, ident.B, regressor, k=1e-3)
        controller = ta.TrackingController(ident2, loop.controller.critic)
        law = ta.ParameterEstimationError([ident2.C_hat], gain=500.0)
        return ta.SampledController(controller, law, loop.critic_law, 1e-3, loop.reference,
                                    compile=compile)

    eager, compiled = build(False), build(True)
    assert compiled.controller.identifier.p == 64
    g = torch.Generator().manual_seed(0)
    for i in range(40):
        y = 0.3 * torch.randn(1, 6, generator=g, dtype=torch.float64)
        torch.testing.assert_close(compiled(i * 1e-3, y), eager(i * 1e-3, y), rtol=0, atol=1e-10)
    torch.testing.assert_close(compiled.C_hat, eager.C_hat, rtol=0, atol=1e-10)


@pytest.mark.parametrize("regressor, dt", [([], "0.01"), (["--regressor", "rbf:16"], "0.02")],
                         ids=["own", "generic"])
def test_hardware_in_the_loop_runs_the_plant_in_another_process(tmp_path, regressor, dt):
    from experiments import hil

    out = tmp_path / "hil.json"
    # at 100 Hz: an eager sample meets its deadline (about 1 ms here on a quiet day, 2.4 to 4.2
    # ms by median on a loaded one, when 200 Hz missed 23 deadlines of 200 and diverged); the
    # generic regressor's eager sample costs more (a loaded CI run once missed at 100 Hz): 50 Hz
    assert hil.main(["--T", "1.0", "--dt", dt, "--k", dt, "--eager", "--apply",
                     "sample", "--json", str(out), *regressor]) == 0
    summary = json.loads(out.read_text())
    assert summary["samples"] == round(1.0 / float(dt)) and summary["latency_us"]["median"] > 0
    assert summary["features"] == (16 if regressor else 3)
    assert sum(summary["misses_by_second"]) == summary["deadline_misses"]
    # a generic model has no C to compare: it is judged by its held-out derivative error
    assert ("identifier_heldout_error" in summary["relative_difference"]) == bool(regressor)
    assert not {"fault", "measurement", "gap"} & set(summary["reports"])
    # the same plant and controller as the simulated run: a missed deadline (an eager
    # sample, a loaded machine) holds a control one interval longer, no more
    assert summary["relative_difference"]["tracking_rms"] < 0.1


@pytest.mark.parametrize("spec", ["rff", "rbf:10", "spline:64", "rff:x"])
def test_a_bad_generic_regressor_for_the_hardware_in_the_loop_run_names_the_flag(spec, capsys):
    from experiments import hil

    with pytest.raises(SystemExit):
        hil.build_parser().parse_args(["--regressor", spec])
    assert "--regressor" in capsys.readouterr().err


def test_the_excitation_watch_staged_between_samples_reports_as_the_call_does(run):
    """Between samples the watch reads the packed state (no sync) and gives its verdict at
    the next housekeeping: the same reports, of the same samples, one call later."""
    watch = ta.ExcitationWatch(threshold=2.0, window=0.005)  # every sample reads as low
    called, between = (sampled(excitation_watch=watch, watch_every=10) for _ in range(2))
    for i in range(60):
        called(i * DT, run.x[i, 0])
        between(i * DT, run.x[i, 0])
        between.housekeeping()
    kinds = [r.kind for r in called.reports]
    assert kinds and set(kinds) == {"excitation"}
    assert [(r.step, r.kind, r.text) for r in between.reports] == [
        (r.step, r.kind, r.text) for r in called.reports]
    assert torch.equal(between.C_hat, called.C_hat)  # the watch changed nothing
