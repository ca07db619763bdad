"""Policy improvement through the identified model: the rollout cost, BFGS, the acceptance rule."""

import math
import warnings

import pytest
import torch

import torchadp as ta
from models import na2014
from problems import autograd_and_packaged_proposals, eager_packages, paper_setup, riccati
from torchadp.bases import Custom, GaussianRBF, Polynomial
from torchadp.improvement import (ModelPolicyImprovement, PolicyImprovement, bfgs,
                                  closed_loop_cost, start_directions)


def paper_controller(C=na2014.C_TRUE, batch_size=1):
    ident = ta.Identifier(na2014.A, na2014.B, na2014.regressor(), k=1e-3, C0=C,
                          batch_size=batch_size)
    critic = ta.Critic(na2014.critic_basis(), na2014.B, na2014.Q, na2014.R, W0=[1.0, 1.0, 1.0],
                       batch_size=batch_size)
    return ta.TrackingController(ident, critic)


def test_rollout_cost_is_the_policy_cost_of_the_true_plant():
    """With C_hat = C and policy_cost's starts, horizon and step: its J, to rounding."""
    controller = paper_controller(batch_size=2)
    W = torch.tensor([na2014.W_BEST, [1.0, 1.0, 1.0]])
    e0, t0 = na2014.starts()
    J, stable = closed_loop_cost(na2014.dynamics, controller, W, controller.identifier.C_hat,
                                 e0, t0, na2014.reference, na2014.COST_HORIZON, na2014.COST_DT,
                                 decay=1e-3)
    torch.testing.assert_close(J, na2014.policy_cost(W)[0], rtol=1e-12, atol=0)
    assert stable.all()


@pytest.mark.parametrize("basis", [na2014.critic_basis(),
                                   Custom(lambda e: torch.stack([e[:, 0] ** 2, e[:, 0] * e[:, 1],
                                                                 e[:, 1] ** 2], -1), 2,
                                          ["e1^2", "e1 e2", "e2^2"])],
                         ids=["quadratic-form", "jacobian"])
def test_cost_gradient_matches_finite_differences(basis):
    """Autograd through the RK4 rollout against central differences, both value-gradient paths."""
    controller = paper_controller()
    controller.critic.basis = basis
    improvement = ModelPolicyImprovement(horizon=2.0, dt=0.1, count=8)
    runs, scale = torch.arange(1), torch.ones(1)

    def J(W):
        return improvement.objective(controller, W, 0.5, na2014.reference, scale, runs)

    W = torch.tensor([[0.7, 0.3, 1.4]], requires_grad=True)
    (grad,) = torch.autograd.grad(J(W).sum(), W)
    h = 1e-6
    fd = torch.stack([(J(W.detach() + h * e) - J(W.detach() - h * e)) / (2 * h)
                      for e in torch.eye(3)], -1)
    torch.testing.assert_close(grad, fd, rtol=1e-6, atol=1e-9)
    assert grad[0, 0] == 0  # W1 (e1^2) acts on no control: B = [0; 2]
    assert grad[0, 1:].abs().min() > 1e-3


def _sensitivity_inputs(batch=2, count=8, horizon=1.0):
    from torchadp.improvement.rollout import rollout_tables
    from torchadp.improvement.sensitivity import stage_tables

    controller = paper_controller(C=[[0.1, -0.4], [0.0, 0.6], [0.1, 0.9]], batch_size=batch)
    improvement = ModelPolicyImprovement(horizon=horizon, dt=0.1, count=count)
    runs, scale = torch.arange(batch), torch.tensor([1.0, 0.5])[:batch]
    C_hat = controller.identifier.C_hat.detach()
    e0, t0 = improvement.starts(2, 0.5, scale)
    e0, xd, us, _, dt = rollout_tables(controller, C_hat, e0, t0, na2014.reference, horizon,
                                       0.1, runs)
    return controller, improvement, runs, scale, (C_hat, e0, stage_tables(xd),
                                                  stage_tables(us)), dt


@pytest.mark.parametrize("written_out", [True, False], ids=["written-out", "as-tensors"])
@pytest.mark.parametrize("graph", [False, pytest.param(True, marks=pytest.mark.compiled)],
                         ids=["loop", "scan"])
def test_sensitivities_give_the_cost_and_gradient_autograd_gives(graph, written_out,
                                                                 monkeypatch):
    from torchadp.improvement import sensitivity

    if not written_out:  # the layout of large sizes
        monkeypatch.setattr(sensitivity, "WRITTEN_OUT_MAX", 0)
    controller, improvement, runs, scale, tables, dt = _sensitivity_inputs()
    assert sensitivity.applies(controller)
    W = torch.tensor([[0.7, 0.3, 1.4], [1.0, 0.9, 0.8]], requires_grad=True)
    J = improvement.objective(controller, W, 0.5, na2014.reference, scale, runs)
    (grad,) = torch.autograd.grad(J.sum(), W)
    J2, stable, grad2 = sensitivity.cost_and_gradient(controller, dt, improvement.decay,
                                                      graph=graph)(W.detach(), *tables)
    torch.testing.assert_close(J2, J.detach(), rtol=1e-12, atol=0)
    torch.testing.assert_close(grad2, grad, rtol=1e-10, atol=1e-14)
    assert grad.abs().max() > 1e-2


def test_an_evaluation_split_among_threads_gives_what_one_thread_gives(monkeypatch):
    from torchadp.improvement import sensitivity

    W = torch.tensor([[0.7, 0.3, 1.4], [1.0, 0.9, 0.8]])
    ran = eager_packages(monkeypatch, run_sample=True)  # the eager rollouts in their place
    # 2 runs of 8 starts: tiles of at most 16, 4, 6 and 1 rollouts are 1, 4 (4 starts of a
    # run), 4 and 16 parts of them; of 22 starts and at most 8 rollouts, 11 tiles of both runs'
    # starts 2 by 2 (blocks of runs and of starts at once)
    for count, threads, most, parts in ((8, 2, 16, 1), (8, 2, 4, 4), (8, 3, 6, 4),
                                        (8, 1, 1, 16), (22, 2, 8, 11)):
        controller, improvement, runs, scale, tables, dt = _sensitivity_inputs(batch=2,
                                                                               count=count)
        whole = sensitivity.cost_and_gradient(controller, dt, improvement.decay)(W, *tables)
        monkeypatch.setattr(sensitivity, "TILE_ROLLOUTS", most)
        split = sensitivity.Packaged(controller, dt, improvement.decay, threads)
        ran.clear()
        assert len(split.split(*tables)) == parts
        for got, expected in zip(split(W, split.split(*tables)), whole):
            assert torch.equal(got, expected)
        assert len(ran) == min(threads, parts)  # the tiles shared among that many threads
    with pytest.raises(ValueError, match="threads must be 'auto' or a positive integer"):
        ModelPolicyImprovement(threads=0)


def test_sensitivities_need_a_quadratic_critic_a_constant_b_and_a_written_jacobian():
    from torchadp.improvement import sensitivity

    controller = paper_controller()
    assert sensitivity.applies(controller)
    controller.identifier.regressor = Custom(na2014._f, 2, ["a", "b", "c"])  # torch.func's
    assert not sensitivity.applies(controller)
    controller = paper_controller()
    controller.critic.basis = GaussianRBF(torch.zeros(3, 2), 1.0)
    assert not sensitivity.applies(controller)


@pytest.mark.compiled
@pytest.mark.parametrize("large", [False, True], ids=["as-tensors-scalar", "written-out-simd"])
def test_a_packaged_improvement_proposes_what_the_autograd_one_does(package_cache, monkeypatch,
                                                                   large):
    from torchadp.improvement import sensitivity

    if large:  # the build of evaluations of many rollouts
        monkeypatch.setattr(sensitivity.Packaged, "SIMD_ROLLOUTS", 16)
    controller, _, runs, scale, _, _ = _sensitivity_inputs(batch=2, count=8)
    W = controller.critic.W_hat.detach().clone()

    def prepared(improvement):
        # prepared as the loop does before its first chunk: another process builds it,
        # and the proposal waits for that package instead of building one itself
        improvement.prepare(controller, na2014.reference)
        assert list(package_cache.glob("*.lock"))

        def fails(*args):
            raise AssertionError("built in this process")
        monkeypatch.setattr(ta.aot, "build", fails)

    found = autograd_and_packaged_proposals(controller, runs, scale, package_cache, prepared)
    for (improvement, _), cache in zip(found, (None, package_cache)):
        fast = improvement._fast
        assert (fast is not None and None not in fast[1].built.values()) == (cache is not None)
        assert fast is None or fast[1].written_out == large
    improvement = found[1][0]
    proposals = [proposal for _, proposal in found]
    assert not list(package_cache.glob("*.lock"))
    assert len(list(package_cache.glob("*.pt2"))) == 1
    for autograd, packaged in zip(*proposals):
        torch.testing.assert_close(packaged, autograd, rtol=1e-9, atol=1e-12)
    assert (proposals[0][1] < proposals[0][2]).all()  # it lowered J
    # a call's results stay its own after the next call (the library reuses its buffers)
    _, _, _, _, tables, _ = _sensitivity_inputs(batch=2, count=8)
    run = next(iter(improvement._fast[1].built.values()))
    first = run(W, *tables)
    # the stage tables are strided views (each step's end is the next one's start): the
    # package reads them as the eager rollouts do, not at the strides it was built for
    assert not tables[2].is_contiguous()
    for got, expected in zip(first, improvement._fast[1].sample(W, *tables)):
        torch.testing.assert_close(got, expected, rtol=1e-10, atol=1e-13)
    kept = [t.clone() for t in first]
    run(W + 0.3, *tables)
    assert all(torch.equal(a, b) for a, b in zip(first, kept))


def test_true_linear_model_gives_the_lqr_gain():
    """x' = A x + u, Q = R = I: the best stationary policy is the Riccati one, from any starts."""
    A = [[-2.0, 2.0], [0.0, -3.0]]  # closed-loop poles below -2: the 4 s horizon's tail < 1e-13
    B = torch.eye(2).tolist()
    zero = Custom(lambda x: x[:, :1] * 0, 2, ["0"])  # no unknown part: C^T f(x) = 0
    ident = ta.Identifier(A, B, zero, k=1e-3)
    critic = ta.Critic(Polynomial(2, degree=2, min_degree=2), B, torch.eye(2), torch.eye(2),
                       W0=[1.0, 0.0, 1.0])
    controller = ta.TrackingController(ident, critic)
    P, W_lqr = riccati(A, B)

    def regulate(t):  # xd = 0
        return torch.zeros(len(t), 2), torch.zeros(len(t), 2)

    improvement = ModelPolicyImprovement(horizon=4.0, dt=0.02, count=4, iterations=40, tol=1e-9)
    W, J, J0, converged = improvement.propose(controller, critic.W_hat.detach().clone(), 0.0,
                                              regulate, torch.ones(1), torch.arange(1))
    assert converged.all() and J < J0
    # the gain R^-1 B^T P of the policy, ue = -1/2 grad V = -P e with V = e^T P e
    P_W = torch.tensor([[W[0, 0], W[0, 1] / 2], [W[0, 1] / 2, W[0, 2]]])
    torch.testing.assert_close(P_W, P, rtol=0, atol=1e-6)  # 3e-7 (RK4 at 0.02 s)


def test_bfgs_minimises_each_run_on_its_own():
    """Two runs of different quadratics in one batch: each reaches its own minimum."""
    centre = torch.tensor([[1.0, -2.0], [3.0, 0.5]])
    scale = torch.tensor([[1.0, 10.0], [0.1, 1.0]])

    def fun(x, rows):
        return (scale[rows] * (x - centre[rows]) ** 2).sum(-1)

    x, f, f0, converged, H = bfgs(fun, torch.zeros(2, 2), iterations=50, tol=1e-12)
    torch.testing.assert_close(x, centre, rtol=0, atol=1e-8)
    assert converged.all() and (f < f0).all()


def test_bfgs_in_groups_of_runs_is_bfgs_on_all_of_them():
    centre = torch.tensor([[1.0, -2.0], [3.0, 0.5], [0.0, 1.0]])
    seen = []

    def fun(x, rows):
        seen.append(len(rows))
        return ((x - centre[rows]) ** 4).sum(-1) + (x * x).sum(-1)

    whole = bfgs(fun, torch.zeros(3, 2), iterations=6)
    assert max(seen) == 3
    seen.clear()
    grouped = bfgs(fun, torch.zeros(3, 2), iterations=6, group=2)
    assert max(seen) == 2
    for a, b in zip(whole, grouped):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


class _Scripted(PolicyImprovement):
    """Proposes fixed weights with fixed costs: the acceptance rule alone."""

    def __init__(self, W_new, J_new, J_old, **when):
        super().__init__(**when)
        self.out = W_new, J_new, J_old

    def propose(self, controller, W, t, reference, scale, runs):
        W_new, J_new, J_old = (v[runs] for v in self.out)
        return W_new, J_new, J_old, torch.ones(len(runs), dtype=torch.bool)


def test_never_takes_weights_with_a_larger_or_non_finite_cost():
    controller = paper_controller(batch_size=4)
    W_new = torch.full((4, 3), 2.0)
    J_old = torch.tensor([1.0, 1.0, 1.0, 1.0])
    J_new = torch.tensor([0.5, 1.5, math.inf, 1.0])  # lower, higher, not finite, equal
    improvement = _Scripted(W_new, J_new, J_old, gate=None)
    taken = improvement.improve(controller, None, 1.0, na2014.reference, torch.ones(4))
    assert taken.tolist() == [True, False, False, False]
    W = controller.critic.W_hat
    assert W[0].tolist() == [2.0] * 3 and all(W[b].tolist() == [1.0] * 3 for b in (1, 2, 3))
    # converged with an unchanged model: no run is due again
    again = improvement.improve(controller, None, 2.0, na2014.reference, torch.ones(4))
    assert not again.any() and len(improvement.history) == 1


def test_improvement_lowers_the_model_cost_and_waits_for_the_gate():
    controller, id_law, _ = paper_setup()
    improvement = ModelPolicyImprovement(count=16, iterations=3)
    # no data yet: C_hat stays at C0 (settled), but the identifier's bound is infinite
    id_law.step(torch.ones(1, 3), torch.zeros(1, 2), 1e-3)
    for t in (0.0, 1.0):
        assert not improvement.improve(controller, id_law, t, na2014.reference,
                                       torch.ones(1)).any()
    with torch.no_grad():
        controller.identifier.C_hat.copy_(torch.tensor(na2014.C_TRUE))
    free = ModelPolicyImprovement(count=16, iterations=3, gate=None)
    W0 = controller.critic.W_hat.detach().clone()
    runs = torch.arange(1)
    before = free.objective(controller, W0, 0.0, na2014.reference, torch.ones(1), runs)
    assert free.improve(controller, id_law, 0.0, na2014.reference, torch.ones(1)).all()
    after = free.objective(controller, controller.critic.W_hat.detach(), 0.0, na2014.reference,
                           torch.ones(1), runs)
    assert after < before - 0.1  # J_W0 2.28 here


def test_the_residual_gate_opens_on_a_model_that_predicts_whatever_lambda_min():
    """Two collinear regressor entries: lambda_min(P1) = 0, so the bound never opens the gate;
    the prediction residual does, for the model that predicts, and not for one that does not."""
    controller = paper_controller(batch_size=2)
    C_hat = controller.identifier.C_hat
    law = ta.ParameterEstimationError([C_hat], gain=1.0)
    C = torch.tensor(na2014.C_TRUE)
    with torch.no_grad():
        C_hat.copy_(torch.stack([C, C + 0.3]))
    for k in range(200):  # phi = [a, a, b]: P1 singular; y predicted exactly by C
        a, b = math.sin(3e-2 * k), math.cos(5e-2 * k)
        phi = torch.tensor([[a, a, b]]).expand(2, 3)
        law.step(phi, phi @ C, 1e-2, update=False)
    residual = law.prediction_residual()
    assert residual[0] < 1e-6 and residual[1] > 0.1
    assert torch.isinf(law.error_bound()).all()
    improvement = _Scripted(torch.full((2, 3), 2.0), torch.zeros(2), torch.ones(2), gate=0.05,
                            gate_on="residual")
    improvement.improve(controller, law, 0.0, na2014.reference, torch.ones(2))  # settling
    assert improvement.improve(controller, law, 1.0, na2014.reference,
                               torch.ones(2)).tolist() == [True, False]
    bound = _Scripted(torch.full((2, 3), 2.0), torch.zeros(2), torch.ones(2), gate=0.5)
    bound.improve(controller, law, 0.0, na2014.reference, torch.ones(2))
    assert not bound.improve(controller, law, 1.0, na2014.reference, torch.ones(2)).any()


def test_loop_improves_the_critic_without_a_critic_law():
    """The paper's plant, eager, 4 s: the gate opens, W_hat moves and the cost falls."""
    controller, id_law, _ = paper_setup()
    improvement = ModelPolicyImprovement(count=32, iterations=6)
    logger = ta.MemoryLogger()
    loop = ta.OnlineLoop(na2014.dynamics, controller, id_law, None, [0.0, 0.0], 4.0, 1e-3,
                         na2014.reference, policy_improvement=improvement, logger=logger)
    tr = loop.run()
    history = tr.extra["improvements"]
    # nothing to compare C_hat with at 1 s; at 2 s it has moved since 1 s: not settled
    assert [h["t"] for h in history] == [3.0, 4.0]
    assert history[0]["taken"] == [True] and history[0]["J_new"][0] < history[0]["J_old"][0]
    assert (tr.W_hat[-1, 0] != tr.W_hat[0, 0]).any() and tr.extra["improvement_s"] > 0
    assert loop.error_scale[0] == pytest.approx(1.0, abs=1e-9)  # e(0) = [0, -1]
    regret = (na2014.policy_cost(tr.W_hat[-1, 0])[0] - na2014.J_BEST) / na2014.J_BEST
    assert regret < 0.05  # W_hat(0) has 0.235
    assert [step for step, _ in logger.history["critic/J_hat"]] == [3000, 4000]
    state = loop.state_dict()["improvement"]
    assert state["history"] == history and state["converged"] is not None


def test_quadratic_form_of_bases():
    x = torch.randn(5, 3, dtype=torch.float64)
    for basis in (Polynomial(3, degree=2, min_degree=2),
                  Polynomial(3, degree=2, min_degree=2) + Polynomial(3, degree=2, min_degree=2)):
        T = basis.quadratic_form()
        torch.testing.assert_close(torch.einsum("bi,fij,bj->bf", x, T, x), basis(x))
    assert Polynomial(3, degree=2).quadratic_form() is None  # has linear terms
    assert GaussianRBF.grid([-1, -1], [1, 1], 2).quadratic_form() is None
    assert (Polynomial(2, degree=2, min_degree=2) + GaussianRBF.grid([-1, -1], [1, 1], 2)
            ).quadratic_form() is None


def test_start_directions_are_unit_and_spread():
    for n, count in ((2, 8), (3, 6), (3, 10)):
        d = start_directions(n, count, dtype=torch.float64)
        torch.testing.assert_close(d.norm(dim=-1), torch.ones(count, dtype=torch.float64))
        assert torch.linalg.matrix_rank(d) == n
    improvement = ModelPolicyImprovement(count=16, directions=8, radii=(0.1, 0.5), window=10.0)
    e0, t0 = improvement.starts(2, 3.0, torch.tensor([2.0], dtype=torch.float64))
    assert e0.shape == (1, 16, 2) and len(set(t0.tolist())) == 16
    assert sorted(set(e0[0].norm(dim=-1).round(decimals=12).tolist())) == [0.2, 1.0]
    assert float(t0.min()) == 3.0 and float(t0.max()) < 13.0
    # a run that has seen no error (a regulator at its set point) starts at the floor
    e0, _ = improvement.starts(2, 0.0, torch.tensor([0.0], dtype=torch.float64))
    assert sorted(set(e0[0].norm(dim=-1).round(decimals=12).tolist())) == [1e-3, 5e-3]


@pytest.mark.parametrize("make, name", [
    (lambda: ModelPolicyImprovement(horizon=0.0), "horizon"),
    (lambda: ModelPolicyImprovement(dt=-1.0), "dt"),
    (lambda: ModelPolicyImprovement(horizon=1.0, dt=2.0), "dt"),
    (lambda: ModelPolicyImprovement(count=0), "count"),
    (lambda: ModelPolicyImprovement(radii=()), "radii"),
    (lambda: ModelPolicyImprovement(floor=0.0), "floor"),
    (lambda: ModelPolicyImprovement(iterations=2.5), "iterations"),
    (lambda: ModelPolicyImprovement(every=math.nan), "every"),
    (lambda: ModelPolicyImprovement(gate=-1.0), "gate"),
    (lambda: ModelPolicyImprovement(model_change=0.0), "model_change"),
    (lambda: ModelPolicyImprovement(settle=-1e-3), "settle"),
    (lambda: ModelPolicyImprovement(gate_on="remark3"), "gate_on"),
])
def test_bad_settings_name_the_argument(make, name):
    with pytest.raises(ValueError, match=name):
        make()


def test_loop_checks_the_improvement():
    controller, id_law, critic_law = paper_setup()
    with pytest.raises(ValueError, match="policy_improvement"):
        ta.OnlineLoop(na2014.dynamics, controller, id_law, None, [0.0, 0.0], 1.0, 1e-3,
                      na2014.reference, policy_improvement="yes")
    gradient = ta.NormalisedGradient([controller.identifier.C_hat], gain=1.0)
    with pytest.raises(ValueError, match="gate"):
        ta.OnlineLoop(na2014.dynamics, controller, gradient, None, [0.0, 0.0], 1.0, 1e-3,
                      na2014.reference, policy_improvement=ModelPolicyImprovement())


# -- HJB samples off the trajectory -------------------------------------------------------------

def _regulator(off, gain=50.0, W0=(1.0, 0.0, 1.0)):
    """The linear problem of ``problems.py`` with its exact model, regulated to 0 from 0."""
    from problems import LIN_A, LIN_B, linear_plant

    ident = ta.Identifier(LIN_A, LIN_B, Polynomial(2, degree=1), k=1e-2)
    critic = ta.Critic(Polynomial(2, degree=2, min_degree=2), LIN_B, torch.eye(2), torch.eye(1),
                       W0=list(W0))
    law = ta.ParameterEstimationError([critic.W_hat], gain=gain, off_trajectory=off)
    zero = lambda t: (torch.zeros(len(t), 2), torch.zeros(len(t), 2))  # noqa: E731
    return linear_plant(), ta.TrackingController(ident, critic), law, zero


def test_off_trajectory_samples_alone_reach_the_riccati_weights():
    """x(0) = 0, xd = 0, no probing: the trajectory carries no data; the points do."""
    plant, controller, law, zero = _regulator(ta.OffTrajectorySamples(count=16))
    # the HJB targets hold ue of earlier weights for the filters' memory: W converges at
    # about the forgetting rate ell = 1 (1e-3 at 5 s, 4e-5 at 8 s)
    tr = ta.simulate(plant, controller, None, law, [0.0, 0.0], 12.0, 1e-2, zero)
    assert tr.x.abs().max() == 0  # nothing moved: every sample of (33) is zero
    _, W_lqr = riccati()
    assert (tr.W_hat[-1, 0] - W_lqr).norm() / W_lqr.norm() < 1e-5
    # without them the law has no data at all and W_hat stays at W0
    plant, controller, law, zero = _regulator(None)
    with pytest.warns(ta.ExcitationWarning, match="critic"):
        tr = ta.simulate(plant, controller, None, law, [0.0, 0.0], 1.5, 1e-2, zero)
    assert tr.W_hat[-1, 0].tolist() == [1.0, 0.0, 1.0]


def test_off_trajectory_normalisation_fixes_the_scale_of_p2_whatever_the_spread():
    """Each normalised sample adds 1 to trace(P2): after 3 s, 1 - exp(-3) for any points."""
    for spread in (1e-2, 1.0, 1e2):
        plant, controller, law, zero = _regulator(ta.OffTrajectorySamples(8, spread=spread),
                                                  gain=1e-9)
        ta.simulate(plant, controller, None, law, [0.0, 0.0], 3.0, 1e-2, zero)
        P = law.filtered_matrices()[0]
        assert P.diagonal(dim1=-2, dim2=-1).sum() == pytest.approx(1 - math.exp(-3), rel=1e-3)


def test_off_trajectory_points_are_reproducible_and_scaled():
    off = ta.OffTrajectorySamples(count=64, spread=2.0, floor=0.5)
    index, scale = torch.tensor([3.0, 3.0, 4.0]), torch.tensor([0.1, 2.0, 2.0])
    e = off.points(index, scale, 3)
    torch.testing.assert_close(e[0] / 0.5, e[1] / 2.0)  # the floor for run 0, same draw
    assert not torch.equal(e[1], e[2])  # the next sample draws new points
    torch.testing.assert_close(off.points(index, scale, 3), e)  # no random state
    rms = (e[1] ** 2).sum(-1).mean().sqrt()
    assert rms == pytest.approx(2.0 * 2.0, rel=0.2)  # E|e|^2 = (spread scale)^2


def test_off_trajectory_settings_are_checked():
    for kwargs, name in (({"count": 0}, "count"), ({"spread": -1.0}, "spread"),
                         ({"floor": math.inf}, "floor")):
        with pytest.raises(ValueError, match=name):
            ta.OffTrajectorySamples(**kwargs)
    controller, id_law, _ = paper_setup()
    with pytest.raises(ValueError, match="off_trajectory"):
        ta.ParameterEstimationError([controller.identifier.C_hat], gain=1.0,
                                    off_trajectory=ta.OffTrajectorySamples())
    with pytest.raises(ValueError, match="off_trajectory"):
        ta.ParameterEstimationError([controller.critic.W_hat], gain=1.0, off_trajectory=16)
    law = ta.ParameterEstimationError([controller.critic.W_hat], gain=1.0,
                                      off_trajectory=ta.OffTrajectorySamples())
    with pytest.raises(ValueError, match="off_trajectory"):
        ta.OnlineLoop(na2014.dynamics, controller, id_law, law, [0.0, 0.0], 1.0, 1e-3,
                      na2014.reference, compile=True)


def test_filter_step_adds_the_held_samples():
    from torchadp.optim.discretize import foh_coefficients
    from torchadp.optim.pee import regressor_filter_step

    g = torch.Generator().manual_seed(0)
    PQ = torch.randn(2, 3, 4, generator=g, dtype=torch.float64)
    s0, s1 = (torch.randn(2, 4, generator=g, dtype=torch.float64) for _ in range(2))
    extra = torch.randn(2, 5, 4, generator=g, dtype=torch.float64)
    decay, c0, c1 = foh_coefficients(1.0, 0.01)
    with_extra = regressor_filter_step(PQ, s0, s1, decay, c0, c1, extra=extra)
    held = (c0 + c1) * torch.einsum("bjp,bjq->bpq", extra[..., :3], extra) / 5
    torch.testing.assert_close(with_extra, regressor_filter_step(PQ, s0, s1, decay, c0, c1)
                               + held)


def test_a_second_loop_on_the_same_improvement_warns_until_it_is_reset():
    controller, id_law, _ = paper_setup()
    improvement = ModelPolicyImprovement(every=0.05)

    def loop(**options):
        return ta.OnlineLoop(na2014.dynamics, controller, id_law, None, [0.0, 0.0], 0.1, 1e-3,
                             na2014.reference, policy_improvement=improvement, **options)

    loop().run()
    with pytest.warns(UserWarning, match="policy_improvement's record"):
        loop()
    controller.reset(), id_law.reset(), improvement.reset()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        loop()


def test_only_the_runs_among_those_given_are_improved():
    """The loop passes its runs not masked by a fault: a masked run's W_hat stays frozen."""
    controller = paper_controller(batch_size=3)
    improvement = _Scripted(torch.full((3, 3), 2.0), torch.zeros(3), torch.ones(3), gate=None)
    taken = improvement.improve(controller, None, 1.0, na2014.reference, torch.ones(3),
                                among=torch.tensor([True, False, True]))
    assert taken.tolist() == [True, False, True]
    assert controller.critic.W_hat[1].tolist() == [1.0, 1.0, 1.0]


def test_a_first_improvement_starts_from_the_batch_inverse_hessian(monkeypatch):
    import torchadp.improvement.rollout as rollout

    seen = {}

    def fake_bfgs(fun, x0, iterations, tol, H0=None, group=None):
        seen["H0"] = H0.clone()
        n = len(x0)
        return x0, torch.zeros(n), torch.ones(n), torch.ones(n, dtype=torch.bool), H0
    monkeypatch.setattr(rollout, "bfgs", fake_bfgs)
    controller = paper_controller(batch_size=3)
    improvement = ModelPolicyImprovement()
    improvement.H = torch.full((3, 3, 3), math.nan, dtype=torch.float64)
    improvement.H[0] = 2 * torch.eye(3)
    improvement.H[1] = 4 * torch.eye(3)
    improvement.propose(controller, torch.ones(2, 3), 0.0, na2014.reference, torch.ones(2),
                        torch.tensor([1, 2]))
    torch.testing.assert_close(seen["H0"], torch.stack([4 * torch.eye(3), 3 * torch.eye(3)])
                               .to(torch.float64))


def test_groups_of_runs_searched_one_after_another_find_what_one_search_finds(monkeypatch):
    import torchadp.improvement.rollout as rollout

    controller = paper_controller(batch_size=3)
    W = torch.tensor([[1.0, 1.0, 1.0], [0.5, 0.3, 2.0], [0.5, 0.1, 1.5]], dtype=torch.float64)

    def propose(rollouts):
        monkeypatch.setattr(rollout, "ROLLOUTS", rollouts)
        improvement = ModelPolicyImprovement(count=16, iterations=3)
        found = improvement.propose(controller, W, 0.0, na2014.reference,
                                    torch.tensor([1.0, 0.5, 2.0]), torch.arange(3))
        return (*found, improvement.H)

    grouped, whole = propose(2 * 16), propose(16384)  # groups of two runs; all in one
    assert (grouped[1] < grouped[2]).all()  # every run's cost fell
    for a, b in zip(grouped, whole):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=0)
