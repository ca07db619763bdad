"""The compiled loop against the eager one: trajectories, faults, resume.

Each distinct graph compiles once (about 15 s on a cold cache, a few seconds
from inductor's disk cache), so these tests share one setting: the paper's
experiment, B = 1, chunks of 400 samples. A run that ends in a part-filled chunk
needs a second, masked graph: only the tests of that chunk run one.
"""

import functools

import pytest
import torch

import torchadp as ta
from experiments import na2014 as experiment
from torchadp.runtime import loop as loop_module
from torchadp import compile as compiling

#: the compiled paths are tested on their torch versions only (torchadp.compile.supported)
pytestmark = pytest.mark.skipif(not compiling.supported(),
                                reason="a torch older than the compiled paths'")

CHUNK = 400


def _settings(**changes):  # the critic law (38): its graph holds the most
    return {**experiment.DEFAULTS, "scenario": "noise-free", "noise": 0.0, "critic": "law",
            **changes}


def _pair(settings, chunk=CHUNK, **options):
    """The same loop run eagerly and compiled."""
    eager = experiment.build(settings, compile=False, **options).run()
    compiled = experiment.build(settings, compile=True, chunk_steps=chunk, **options).run()
    return eager, compiled


@pytest.mark.parametrize("scenario,noise,gate", [("noise-free", 0.0, None), ("noise", 0.1, 0.05)])
def test_compiled_matches_eager_on_both_scenarios(scenario, noise, gate):
    # 2.8 s (7 whole chunks): the identifier's transient, 2.8 s of noise (held 1 ms); without
    # noise the critic learns from t = 0 (the paper's way), with noise behind the default gate.
    # (Noise and learning from t = 0 together amplify rounding: there the two differ by 2e-7
    # at 3 s.)
    eager, compiled = _pair(_settings(scenario=scenario, noise=noise, T=2.8, critic_gate=gate))
    assert compiled.steps == eager.steps == 2800
    for name in ("x", "u", "C_hat", "W_hat", "excitation_identifier", "excitation_critic"):
        torch.testing.assert_close(getattr(compiled, name), getattr(eager, name),
                                   rtol=0, atol=1e-10, msg=name)
    if gate is None:
        assert (eager.W_hat[-1] - eager.W_hat[0]).abs().max() > 0.1  # the critic learnt


def test_a_fault_in_a_chunk_is_reported_at_its_exact_step(tmp_path):
    # C_hat[2, 1] overshoots its true 1.0 to about 1.09 near t = 1 s: out of bound
    settings = _settings(T=2.0, weight_bound=1.05)
    errors = {}
    for compile in (False, True):
        path = tmp_path / f"{compile}.pt"
        loop = experiment.build(settings, checkpoint_path=path, compile=compile,
                                chunk_steps=CHUNK)
        with pytest.raises(ta.Divergence) as info:
            loop.run()
        errors[compile] = (info.value, torch.load(path, weights_only=True))
    (eager, eager_state), (compiled, compiled_state) = errors[False], errors[True]
    assert (compiled.step, compiled.run, compiled.signal) == (eager.step, eager.run, eager.signal)
    assert compiled_state["step"] == eager_state["step"] == eager.step - 1
    torch.testing.assert_close(compiled_state["x"], eager_state["x"], rtol=0, atol=1e-12)
    assert compiled.trajectory.x.shape == eager.trajectory.x.shape


class _StopAtLog(ta.Logger):
    """Raises KeyboardInterrupt when the loop logs step ``at`` (between two chunks)."""

    def __init__(self, at):
        self.at = at

    def log_metrics(self, metrics, step):
        if step == self.at:
            raise KeyboardInterrupt


def _interrupted_and_resumed(settings, at, path, chunk=CHUNK):
    """``(checkpoint, resumed trajectory)`` of a compiled run stopped where it logs step ``at``."""
    first = experiment.build(settings, logger=_StopAtLog(at), checkpoint_path=path,
                             compile=True, chunk_steps=chunk)
    with pytest.raises(KeyboardInterrupt):
        first.run()
    state = torch.load(path, weights_only=True)
    second = experiment.build(state["metadata"]["settings"], checkpoint_path=path,
                              compile=True, chunk_steps=chunk)
    second.load_state_dict(state)
    return state, second.run()


def test_compiled_run_interrupted_and_resumed_equals_the_whole_run_bit_for_bit(tmp_path):
    settings = _settings(scenario="noise", noise=0.1, T=2.0)
    whole = experiment.build(settings, compile=True, chunk_steps=CHUNK).run()
    state, resumed = _interrupted_and_resumed(settings, 1100, tmp_path / "ck.pt")
    assert state["step"] == 800  # the last whole chunk before the interrupted one
    for name in ("x", "u", "C_hat", "W_hat", "excitation_identifier", "excitation_critic"):
        assert torch.equal(getattr(resumed, name), getattr(whole, name)), name


def test_compiled_policy_improvement_matches_eager_and_resumes_bit_for_bit(tmp_path,
                                                                         monkeypatch):
    # the main command's critic: no critic law, W_hat improved between chunks at 3 and 4 s
    # (chunks of 500: whole chunks between the improvements, one graph)
    settings, chunk = _settings(critic="improvement", T=4.0), 500
    prepared = []  # a compiled loop prepares the improvement's package once, before its chunks
    monkeypatch.setattr(ta.improvement.ModelPolicyImprovement, "prepare",
                        lambda self, controller, reference: prepared.append(self))
    eager, whole = _pair(settings, chunk)
    assert len(prepared) == 1
    # nothing to compare C_hat with at 1 s, C_hat still moving at 2 s
    assert [h["t"] for h in whole.extra["improvements"]] == [3.0, 4.0]
    assert whole.extra["improvements"][0]["taken"] == [True]
    for name in ("x", "u", "C_hat", "W_hat"):
        torch.testing.assert_close(getattr(whole, name), getattr(eager, name), rtol=0,
                                   atol=1e-10, msg=name)
    state, resumed = _interrupted_and_resumed(settings, 3100, tmp_path / "ck.pt", chunk)
    assert len(prepared) == 2  # the interrupted run's start; not the resumed one's
    assert state["step"] == 3000 and len(state["improvement"]["history"]) == 1
    for name in ("x", "u", "C_hat", "W_hat"):
        assert torch.equal(getattr(resumed, name), getattr(whole, name)), name
    assert resumed.extra["improvements"] == whole.extra["improvements"]


def test_compile_settings_are_checked_and_auto_stays_eager_for_short_runs():
    loop = experiment.build(_settings(T=1.0), compile="auto")
    assert loop._chunk is None  # 1000 steps: not worth a compile
    assert experiment.build(_settings(T=10.0), compile="auto")._chunk is not None
    with pytest.raises(ValueError, match="compile must be True, False or 'auto'"):
        experiment.build(_settings(T=1.0), compile="yes")
    with pytest.raises(ValueError, match="chunk_steps must be a positive integer"):
        experiment.build(_settings(T=1.0), compile=True, chunk_steps=0)


def test_auto_falls_back_to_eager_when_the_plant_cannot_be_compiled(monkeypatch):
    from models import na2014

    def branchy(x, u):  # a Python branch on a tensor's value: no whole graph to be had
        return na2014.dynamics(x, u) * (1.0 if float(x.abs().sum()) >= 0 else -1.0)

    monkeypatch.setattr(loop_module, "COMPILE_MIN_STEPS", 10)
    settings = _settings(T=0.05)
    auto = experiment.build(settings, compile="auto")
    auto.plant = branchy
    with pytest.warns(RuntimeWarning, match="could not be compiled.*running eagerly"):
        tr = auto.run()
    eager = experiment.build(settings, compile=False)
    eager.plant = branchy
    assert torch.equal(tr.x, eager.run().x)


@pytest.mark.forks_a_build  # (see tests/conftest.py)
def test_auto_runs_a_first_run_eagerly_and_leaves_its_package_built_for_the_next(
        package_cache, monkeypatch):
    monkeypatch.setattr(loop_module, "COMPILE_MIN_STEPS", 10)
    settings = _settings(T=0.8)  # two whole chunks of 400
    eager = experiment.build(settings, compile=False).run()
    first = experiment.build(settings, compile="auto", chunk_steps=CHUNK).run()
    # eager throughout, its package building after the run: the eager run's numbers
    assert first.extra["compiled_from_s"] is None and torch.equal(first.C_hat, eager.C_hat)
    assert ta.aot.wait_for_builds() == 1 and len(list(package_cache.glob("*.pt2"))) == 1
    second = experiment.build(settings, compile="auto", chunk_steps=CHUNK)
    tr = second.run()
    assert tr.extra["compiled_from_s"] == pytest.approx(0.001)  # from its first chunk
    assert second._chunk.packaged is not None
    torch.testing.assert_close(tr.C_hat, eager.C_hat, rtol=1e-10, atol=1e-10)


def test_compiled_run_logs_what_the_eager_run_logs():
    settings = _settings(T=0.9)  # chunks of 400, 400 and a part-filled 100
    logs = {}
    for compile in (False, True):
        logs[compile] = ta.MemoryLogger()
        experiment.build(settings, logs[compile], compile=compile, chunk_steps=CHUNK).run()
    eager, compiled = logs[False].history, logs[True].history
    assert sorted(compiled) == sorted(eager) and len(eager) > 20
    for tag, points in eager.items():
        assert [s for s, _ in compiled[tag]] == [s for s, _ in points], tag
        # log10 of a lambda_min near rounding: a relative difference, 1e-6 in log10 is 2e-6
        tol = 1e-6 if "log10_" in tag else 1e-10
        assert max(abs(a - b) for (_, a), (_, b) in zip(compiled[tag], points)) < tol, tag


def test_compiled_probing_matches_eager():
    settings = _settings(T=0.8)
    probe = ta.SumOfSinusoids(0.5, (1, 1), seed=3)
    eager = experiment.build(settings, probing=probe, compile=False).run()
    compiled = experiment.build(settings, probing=probe, compile=True, chunk_steps=CHUNK).run()
    torch.testing.assert_close(compiled.u, eager.u, rtol=0, atol=1e-10)
    plain = experiment.build(settings, compile=False).run()
    assert (eager.u - plain.u).abs().max() > 0.1  # the probing reached the plant


def test_packing_round_trips_every_tensor_exactly():
    from torchadp.runtime.step import Packing

    g = torch.Generator().manual_seed(0)
    B = 3
    state = {"x": torch.randn(B, 2, generator=g, dtype=torch.float64),
             "C_hat": torch.randn(B, 3, 2, generator=g, dtype=torch.float64),
             "learning": torch.tensor([True, False, True])}
    packing = Packing(state, lead=1)
    flat = packing.pack(state, torch.float64)
    assert flat.shape == (2 + 6 + 1, B) and packing.width == 9
    assert torch.equal(flat[:2], state["x"].T)  # batch last: each entry contiguous over runs
    back = packing.unpack(flat)
    for key, value in state.items():
        assert back[key].dtype == value.dtype and torch.equal(back[key], value), key
    # a time table: (K, B, .) packs to (K, width, B) and unpacks sample by sample
    table = {"ref": torch.randn(5, B, 2, generator=g, dtype=torch.float64),
             "noise": torch.randn(5, B, 1, generator=g, dtype=torch.float64)}
    inputs = Packing(table, lead=2)
    flat = inputs.pack(table, torch.float64)
    assert flat.shape == (5, 3, B)
    assert torch.equal(inputs.unpack(flat[4])["ref"], table["ref"][4])


def test_whole_chunks_are_chosen_where_they_fit_the_run():
    from torchadp.runtime.chunked import chunk_steps as _chunk_steps

    loop = experiment.build(_settings(T=20.0, batch=256), compile=True)
    # records every 10th sample (the ones booked): 4880 samples of 256 runs fit; the largest
    # length below that which divides the run (20,000 samples) is 4000
    assert (loop._chunk_steps, loop._chunk.stride) == (4000, 10)
    ident, critic = loop.controller.identifier, loop.controller.critic
    # 2048 runs: at most 610 by memory; 20000 = 40 x 500
    assert _chunk_steps(None, 2048, ident, critic, 10, 0, 20000, 10) == 500
    # no divisor of the run in [steps / 2, steps]: the largest chunk, the last part-filled
    assert _chunk_steps(None, 2048, ident, critic, 10, 0, 20030, 10) == 610
    assert _chunk_steps(None, 2048, ident, critic, 10, 300, 20000, 10) == 300  # checkpoints
    assert _chunk_steps(None, 2048, ident, critic, 10, 0, 20000) == 50  # every sample: 61 at most


def test_a_chunk_whose_stack_allocation_fails_compiles_without_it(monkeypatch):
    from torchadp.compile.inductor import OPTION, stack_allocation_options
    from torchadp.runtime.step import CompiledChunk

    assert OPTION in stack_allocation_options()  # this torch has what the stack needs
    jit = CompiledChunk._jit

    def failing_with_the_stack(self, graph):
        compiled = jit(self, graph)
        if OPTION in self.options:
            def fails(*args):
                raise RuntimeError("C++ compile error")
            return fails
        return compiled

    monkeypatch.setattr(CompiledChunk, "_jit", failing_with_the_stack)
    settings = _settings(T=0.8)
    compiled = experiment.build(settings, compile=True, chunk_steps=CHUNK)
    run = compiled.run()
    assert OPTION not in compiled._chunk.options
    eager = experiment.build(settings, compile=False).run()
    torch.testing.assert_close(run.W_hat, eager.W_hat, rtol=0, atol=1e-10)


def test_the_chunk_records_the_booked_samples_only():
    from torchadp.runtime.step import CompiledChunk

    quiet = experiment.build(_settings(T=2.0), compile=True, chunk_steps=CHUNK)
    assert quiet._chunk.stride == 10  # the records' samples
    # logged every 25th sample too: every 5th is booked
    logged = experiment.build(_settings(T=2.0, log_every=25), logger=ta.MemoryLogger(),
                              compile=True, chunk_steps=CHUNK)
    assert logged._chunk.stride == 5
    step = quiet._chunk_step
    with pytest.raises(ValueError, match="stride"):
        CompiledChunk(step, torch.device("cpu"), masked=True, stride=10)
    with pytest.raises(ValueError, match="stride"):
        CompiledChunk(step, torch.device("cpu"), stride=0)
    inputs = {k: tuple(t[:15] for t in v) if isinstance(v, tuple) else v[:15]
              for k, v in quiet._chunk_inputs(1, CHUNK).items() if k != "active"}
    with pytest.raises(ValueError, match="multiple"):
        quiet._chunk(quiet._live(), inputs)


def test_tiles_of_the_batch_run_in_threads_as_one_batch(monkeypatch, package_cache):
    from torchadp import aot
    from torchadp.runtime import step
    from torchadp.runtime.step import CompiledChunk

    # four runs with their own noise: two tiles of two, each in its own thread (800 samples,
    # two chunks), through one package built as for many runs: every buffer with its runs
    # last in memory, in SIMD over them (torchadp.compile.inductor.batch_last)
    monkeypatch.setattr(step, "BATCH_LAST_RUNS", 2)
    built, packaged = [], aot.packaged
    monkeypatch.setattr(aot, "packaged", lambda *a, **k: built.append(a[4]) or packaged(*a, **k))
    settings = _settings(scenario="noise", noise=0.1, critic_gate=0.05, T=0.8, batch=4)
    eager = experiment.build(settings, compile=False).run()
    loop = experiment.build(settings, compile=True, chunk_steps=CHUNK, threads=2)
    assert (loop.tiles, loop.threads) == (2, 1)
    compiled = loop.run()
    assert [options.get(aot.BATCH_LAST) for options in built] == [2]
    assert loop._chunk.packaged is not None
    assert (eager.x[-1, 0] - eager.x[-1, 1]).abs().max() > 1e-3  # the runs differ
    for name in ("x", "u", "C_hat", "W_hat", "excitation_identifier", "excitation_critic"):
        torch.testing.assert_close(getattr(compiled, name), getattr(eager, name),
                                   rtol=0, atol=1e-10, msg=name)
    assert compiled.extra["chunk_threads"] == 2 and loop._chunk.tiles == 2
    with pytest.raises(ValueError, match="tiles"):
        CompiledChunk(loop._chunk_step, torch.device("cpu"), tiles=0)
    with pytest.raises(ValueError, match="divide"):
        CompiledChunk(loop._chunk_step, torch.device("cpu"), tiles=3)(loop._live(), {})


def test_a_state_dependent_input_gain_compiles_and_matches_eager():
    """g(x) (the Vamvoudakis-Lewis plant): its pseudo-inverse in the chunk is elementwise."""
    from models import vl2010

    def loop(compile):
        ident = ta.Identifier(vl2010.A, vl2010.input_gain, vl2010.regressor(), k=1e-3)
        critic = ta.Critic(vl2010.critic_basis(), vl2010.input_gain, vl2010.Q, vl2010.R,
                           W0=vl2010.W0)
        laws = (ta.ParameterEstimationError([ident.C_hat], gain=100.0, ell=1.0),
                ta.ParameterEstimationError([critic.W_hat], gain=10.0, ell=1.0))
        return ta.OnlineLoop(vl2010.dynamics, ta.TrackingController(ident, critic), *laws,
                             torch.tensor(vl2010.X0), 0.8, 1e-3, vl2010.reference,
                             probing=ta.VamvoudakisLewisProbe((1, 1), amplitude=1.0),
                             compile=compile, chunk_steps=CHUNK)

    compiled = loop(True)
    assert compiled._chunk is not None
    eager, run = loop(False).run(), compiled.run()
    for name in ("x", "u", "C_hat", "W_hat"):
        torch.testing.assert_close(getattr(run, name), getattr(eager, name), rtol=0,
                                   atol=1e-10, msg=name)
    assert (eager.C_hat[-1] - eager.C_hat[0]).abs().max() > 0.01  # the identifier learnt


def test_compiled_chunks_end_at_the_callback_and_it_sees_what_the_eager_run_sees():
    settings = _settings(T=0.9)
    seen = {}
    for compile in (False, True):
        calls = seen[compile] = []
        experiment.build(settings, compile=compile, chunk_steps=CHUNK, callback_every=0.25,
                         callback=lambda loop: calls.append((loop.step, loop.recorded()))).run()
    assert [s for s, _ in seen[True]] == [s for s, _ in seen[False]] == [250, 500, 750]
    for (_, eager), (_, compiled) in zip(seen[False], seen[True]):
        torch.testing.assert_close(compiled.W_hat, eager.W_hat, rtol=0, atol=1e-10)
        torch.testing.assert_close(compiled.x, eager.x, rtol=0, atol=1e-10)


def test_a_chunk_of_large_laws_takes_the_library_solves_and_matches_eager(monkeypatch):
    # above COMPILE_MAX_FEATURES (l = 21 at n = 6) the chunk calls torch.linalg's solves and
    # the critic's Krylov step (forced here: 2 of 21) instead of writing them out. Traced as
    # one graph (fullgraph) and run by AOT autograd's eager backend: inductor's C++ of it
    # takes about 90 s to build here (docs/speed.md). The
    # filters' [P | Q] join the carried state laid out in their own shapes, as at n = 32
    from experiments import scaling
    from torchadp.runtime import step

    monkeypatch.setattr(step, "LAID_OUT_MIN", 64)
    compile = torch.compile
    monkeypatch.setattr(torch, "compile", lambda f, fullgraph, dynamic, options: compile(
        f, fullgraph=fullgraph, dynamic=dynamic, backend="aot_eager"))
    settings = {**scaling.DEFAULTS, "T": 0.2, "krylov_dim": 2, "critic_gate": None}
    runs = {}
    for compiled in (False, True):
        loop, _ = scaling.build(6, settings, compile=compiled, chunk_steps=100)
        assert (loop._chunk is not None) == compiled
        runs[compiled] = loop.run()
    assert not loop._chunk_step.unrolled and loop._chunk_step.graph
    eager, compiled = runs[False], runs[True]
    for name in ("x", "u", "C_hat", "W_hat", "excitation_identifier", "excitation_critic"):
        torch.testing.assert_close(getattr(compiled, name), getattr(eager, name),
                                   rtol=0, atol=1e-10, msg=name)
    assert (eager.W_hat[-1] - eager.W_hat[0]).abs().max() > 1e-3  # the critic learnt
    # 'auto' compiles such sizes too, for a long run (its package built in the background)
    assert scaling.build(6, {**settings, "T": 20.0})[0]._chunk is not None


def test_the_recursive_least_squares_step_compiled_gives_the_eager_run():
    """A 4-state converse-HJB plant learnt with 55 whitened random features by the
    least-squares form's recursive step (and a critic law of 10 weights, written out in
    the large identifier's graph): the compiled chunks give the eager run's states and
    controls to 1e-12; C_hat to 1e-7 of itself, its directions excited near the
    regulariser amplifying the rounding."""
    import numpy as np
    from experiments import generic_scaling as gs
    from torchadp.bases import Polynomial

    def loop(compile):
        model, reference = gs.make_plant("converse", 4, 0), gs._reference("converse", 4)
        basis = gs.make_basis(model, 4, "rff", 60, True, gs.box_states(reference, 0.6, 0.4),
                              1.5, 0)
        B, Q = model.input_gain(), torch.tensor(model.Q)
        ident = ta.Identifier(torch.tensor(model.A), B, basis, k=1e-3)
        critic = ta.Critic(Polynomial(4, 2, min_degree=2), B, Q, model.R,
                           W0=gs._w0("converse", model, dict(gs.DEFAULTS)))
        law = ta.ParameterEstimationError([ident.C_hat], gain=500.0, ell=0.02,
                                          least_squares=1e-10)
        assert law.param_groups[0]["recursive"] and ident.p == 55
        probe = ta.SumOfSinusoids(0.4, (1, model.m), frequencies=np.geomspace(0.5, 60, 4),
                                  seed=1)
        return ta.OnlineLoop(model.dynamics(), ta.TrackingController(ident, critic), law,
                             ta.ParameterEstimationError([critic.W_hat], gain=5.0),
                             reference(torch.zeros(1))[0][0], 0.6, 1e-3, reference,
                             probing=probe, compile=compile, chunk_steps=200,
                             excitation_watch=None)

    eager, compiled = loop(False).run(), loop(True).run()
    assert compiled.extra["compiled_from_s"] is not None
    for name in ("x", "u", "W_hat"):
        torch.testing.assert_close(getattr(compiled, name), getattr(eager, name), rtol=0,
                                   atol=1e-12, msg=name)
    C = eager.C_hat
    assert float((compiled.C_hat - C).abs().max()) < 1e-7 * float(C.abs().max())
    assert float(C[-1].abs().max()) > 0.1  # the identifier learnt


def test_records_solved_beside_the_loop_are_those_solved_in_it(monkeypatch):
    # without a watch or a logger the recorder alone reads the records' eigenvalues: large
    # ones (here all: the threshold forced to 0) are solved beside the next chunk
    from torchadp.utils import threads

    settings = _settings(T=0.9)
    runs, solved = {}, []
    beside = threads.beside
    monkeypatch.setattr(threads, "beside", lambda call: solved.append(call) or beside(call))
    for later in (False, True):
        if later:
            monkeypatch.setattr(loop_module, "SPLIT_RANGES_ABOVE", 0)
        seen = []
        loop = experiment.build(settings, compile=True, chunk_steps=CHUNK, excitation_watch=None,
                                callback_every=0.25, callback=lambda loop: seen.append(
                                    loop.recorded().excitation_identifier.clone()))
        runs[later] = loop.run(), seen
        assert bool(solved) == later
    (whole, seen_now), (later, seen_later) = runs[False], runs[True]
    for name in ("x", "W_hat"):
        assert torch.equal(getattr(later, name), getattr(whole, name)), name
    # beside the loop by the warm-started solve (torchadp.utils.eigen), in it by eigvalsh:
    # the same to the solve's tolerance (and eigvalsh's rounding, a few eps ||P||)
    from torchadp.utils import eigen

    largest = max(float(torch.linalg.matrix_norm(call.args[0]).max()) for call in solved)
    close = functools.partial(torch.testing.assert_close, rtol=2 * eigen.RTOL,
                              atol=2 * eigen.ATOL_EPS * torch.finfo(torch.float64).eps * largest)
    for name in ("excitation_identifier", "excitation_critic"):
        close(getattr(later, name), getattr(whole, name), msg=name)
    assert torch.isfinite(later.excitation_identifier).all()
    # what a callback reads mid-run is booked: no placeholder left
    assert len(seen_now) == len(seen_later) == 3
    for a, b in zip(seen_later, seen_now):
        close(a, b)
