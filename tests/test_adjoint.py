"""The improvement's packaged RK4 step and its adjoint, against autograd through the rollout.

They serve the controllers the forward sensitivities do not: an input gain
``g(x)`` of the state, a learnt input matrix, a critic basis that is not
quadratic. A whitened regressor's map goes into the weights (``linear_map``).
"""

import pytest
import torch

import torchadp as ta
from models import na2014
from problems import autograd_and_packaged_proposals, eager_packages
from torchadp.bases import GaussianRBF, Polynomial, RandomFourier, Whitened
from torchadp.improvement import ModelPolicyImprovement, adjoint, sensitivity
from torchadp.improvement.stages import identified_model


def _g(x):  # an input gain of the state: g(x) = (cos(2 x1) + 2) B
    return (torch.cos(2 * x[:, 0]) + 2)[:, None, None] * torch.tensor(na2014.B).to(x)


def _controller(case, batch=2):
    B = _g if case in ("state-gain", "whitened") else na2014.B
    regressor = na2014.regressor()
    if case == "whitened":
        states = torch.randn(200, 2, generator=torch.Generator().manual_seed(0))
        regressor = Whitened(Polynomial(2, 1) + RandomFourier(2, 6, seed=1), states)
    rows = regressor.n_features + (case == "learnt-input")  # (and B_hat - B's row)
    C0 = torch.linspace(-0.4, 0.9, rows * 2).reshape(-1, 2)
    ident = ta.Identifier(na2014.A, B, regressor, k=1e-3, C0=C0, batch_size=batch,
                          input_set=(ta.InputGainSet.relative(na2014.B, 0.5)
                                     if case == "learnt-input" else None))
    basis = (GaussianRBF(torch.tensor([[0.0, 0.0], [0.5, -0.5], [-0.5, 0.5]]), 1.0)
             if case == "rbf-critic" else na2014.critic_basis())
    critic = ta.Critic(basis, B, na2014.Q, na2014.R, W0=[1.0, 1.0, 1.0], batch_size=batch)
    return ta.TrackingController(ident, critic)


CASES = ["state-gain", "whitened", "learnt-input", "rbf-critic"]


def _inputs(case, count=8):
    controller = _controller(case)
    improvement = ModelPolicyImprovement(horizon=1.0, dt=0.1, count=count, iterations=4)
    runs, scale = torch.arange(2), torch.tensor([1.0, 0.5])
    return controller, improvement, runs, scale


@pytest.mark.parametrize("case", CASES)
def test_the_adjoint_gives_the_cost_and_gradient_autograd_gives(case):
    controller, improvement, runs, scale = _inputs(case)
    assert not sensitivity.applies(controller)
    W = torch.tensor([[0.7, 0.3, 1.4], [1.0, 0.9, 0.8]], requires_grad=True)
    J = improvement.objective(controller, W, 0.5, na2014.reference, scale, runs)
    (grad,) = torch.autograd.grad(J.sum(), W)
    adj = adjoint.Adjoint(controller, improvement.count, 0.1, improvement.decay)
    tables = adj.split(*improvement._stage_tables(controller, 0.5, na2014.reference, scale,
                                                  runs))
    J2, stable, grad2 = adjoint.evaluate(adj.forward, adj.backward, W.detach(), tables[0],
                                         improvement.count, improvement.decay)
    torch.testing.assert_close(J2, J.detach(), rtol=1e-12, atol=0)
    torch.testing.assert_close(grad2, grad, rtol=1e-10, atol=1e-14)
    assert grad.abs().max() > 1e-2 and stable.dtype == torch.bool


def test_tiles_of_the_starts_in_threads_give_what_one_tile_gives(monkeypatch):
    ran = eager_packages(monkeypatch)  # the eager step in the package's place
    controller, improvement, runs, scale = _inputs("learnt-input", count=12)
    W = torch.tensor([[0.7, 0.3, 1.4], [1.0, 0.9, 0.8]])
    tables = improvement._stage_tables(controller, 0.5, na2014.reference, scale, runs)
    whole = None
    for threads in (1, 2, 3):
        adj = adjoint.Adjoint(controller, 12, 0.1, improvement.decay, threads)
        tiles = adj.split(*tables)
        assert len(tiles) == threads and tiles[0][1].shape == (2 * 12 // threads, 2)
        ran.clear()
        found = adj(W, tiles)
        assert len(ran) == threads
        whole = found if whole is None else whole
        for got, want in zip(found, whole):
            torch.testing.assert_close(got, want, rtol=1e-13, atol=1e-15)
    with pytest.raises(ValueError, match="threads must divide the starts"):
        adjoint.Adjoint(controller, 12, 0.1, improvement.decay, 5)


def test_a_whitened_regressor_is_its_inner_features_mapped():
    states = torch.randn(300, 3, generator=torch.Generator().manual_seed(2))
    inner = Polynomial(3, 1) + RandomFourier(3, 10, seed=0)
    twice = Whitened(Whitened(inner, states), states[:100] * 0.5)
    x = torch.randn(50, 3, generator=torch.Generator().manual_seed(3))
    for basis in (Whitened(inner, states), twice):
        found, M = basis.linear_map()
        assert found is inner
        torch.testing.assert_close(found(x) @ M, basis(x), rtol=0, atol=1e-12)
    assert inner.linear_map() == (inner, None)
    # the rollouts' model takes (M C)^T inner(x): the model of the whitened features
    controller = _controller("whitened", batch=1)
    ident = controller.identifier
    C_hat = ident.C_hat.detach()
    xs, u = torch.randn(4, 2, dtype=C_hat.dtype), torch.randn(4, 1, dtype=C_hat.dtype)
    want = xs @ ident.A.T + ident.regressor(xs) @ C_hat[0] + (_g(xs) @ u[..., None])[..., 0]
    torch.testing.assert_close(identified_model(ident, C_hat, 4)(xs, u), want, rtol=0,
                               atol=1e-12)


@pytest.mark.compiled
@pytest.mark.packages
def test_a_packaged_adjoint_improvement_proposes_what_the_autograd_one_does(package_cache):
    controller, _, runs, scale = _inputs("state-gain")
    found = autograd_and_packaged_proposals(controller, runs, scale, package_cache)
    assert [improvement._fast is not None for improvement, _ in found] == [False, True]
    fast = found[1][0]._fast
    proposals = [proposal for _, proposal in found]
    assert isinstance(fast[1], adjoint.Adjoint) and None not in fast[1].built.values()
    assert len(list(package_cache.glob("*.pt2"))) == 2  # the step and its adjoint
    for autograd, packaged in zip(*proposals):
        torch.testing.assert_close(packaged, autograd, rtol=1e-9, atol=1e-12)
    assert (proposals[0][1] < proposals[0][2]).all()  # it lowered J
