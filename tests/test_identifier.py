"""Identifier filters (4) and regression (11) against exact truths."""

import pytest
import torch

import torchadp as ta
from models import na2014
from problems import C_TRUE, paper_setup
from torchadp.runtime.step import rk4_step


def regression_residual(dt, T=1.0, x0=(0.3, -0.2)):
    """max |y - C^T f_f| along an open-loop run of the paper's plant with u = sin 3t."""
    ident = ta.Identifier(na2014.A, na2014.B, na2014.regressor(), k=1e-3)
    x = torch.tensor([x0])
    ident.start(x)
    worst = 0.0
    for i in range(round(T / dt)):
        u = torch.tensor([[torch.sin(torch.tensor(3 * i * dt)).item()]])
        x = rk4_step(na2014.dynamics, x, u, dt)
        ident.update(x, u, dt)
        phi, y = ident.regression()
        worst = max(worst, (y - phi @ C_TRUE()).abs().max().item())
    return worst


def test_filtered_regression_holds_to_second_order():
    coarse, fine = regression_residual(2e-3), regression_residual(1e-3)
    assert fine < 1e-4
    assert coarse / fine == pytest.approx(4.0, rel=0.1)


def test_identifier_converges_with_critic_frozen_at_W_star():
    controller, id_law, _ = paper_setup(W0=na2014.W_STAR, gamma2=None)
    tr = ta.simulate(na2014.dynamics, controller, id_law, None, [0.0, 0.0], 5.0, 1e-3,
                     na2014.reference)
    rel = (tr.C_hat[-1, 0] - C_TRUE()).norm() / C_TRUE().norm()
    assert rel < 1e-4
    assert (tr.W_hat == torch.tensor(na2014.W_STAR)).all()  # frozen critic
    assert tr.excitation_identifier[tr.t > 0.5].min() > 0  # Remark 3 holds


def test_nonzero_initial_state_gives_no_spurious_jump():
    """Filters at zero with x(0) != 0: (x - x_f)/k would start at x(0)/k = 1000."""
    controller, id_law, _ = paper_setup(gamma2=None)
    tr = ta.simulate(na2014.dynamics, controller, id_law, None, [1.0, -1.0], 0.2, 1e-3,
                     na2014.reference, record_every=1)
    assert (tr.C_hat - C_TRUE()).flatten(2).norm(dim=-1).max() < 2 * C_TRUE().norm()


def test_drift_is_the_identified_model():
    ident = ta.Identifier(na2014.A, na2014.B, na2014.regressor(), k=1e-3, C0=na2014.C_TRUE)
    x, u = torch.randn(4, 2), torch.randn(4, 1)
    want = na2014.dynamics(x, u) - u @ torch.tensor(na2014.B).T
    torch.testing.assert_close(ident.drift(x), want)


BAD = [
    (dict(A=[[1.0, 0.0]]), "A must be square"),
    (dict(A=[[float("nan"), 0.0], [0.0, 1.0]]), "A must be finite"),
    (dict(B=[[1.0], [0.0], [0.0]]), "B must have shape"),
    (dict(k=0.0), "k must be"),
    (dict(k=-1e-3), "k must be"),
    (dict(C0=[[0.0, 0.0]]), "C0 must have shape"),
    (dict(batch_size=0), "batch_size"),
    (dict(regressor=lambda x: x), "regressor must be a Basis"),
    (dict(regressor=ta.bases.Polynomial(3, 1)), "regressor takes 3 inputs"),
]


@pytest.mark.parametrize("change,message", BAD, ids=[m for _, m in BAD])
def test_bad_settings_raise(change, message):
    kwargs = dict(A=na2014.A, B=na2014.B, regressor=na2014.regressor(), k=1e-3)
    kwargs.update(change)
    with pytest.raises(ValueError, match=message):
        ta.Identifier(**kwargs)
