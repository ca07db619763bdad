"""An input matrix known only roughly, learnt in a box: its regression, projection and control."""

import warnings

import numpy as np
import pytest
import torch

import torchadp as ta
from benchmarks import input_gain
from models import linear, na2014
from problems import C_TRUE
from torchadp.runtime.step import rk4_step

B_TRUE = torch.tensor(na2014.B, dtype=torch.float64)  # (2, 1): the paper's gain 2 on x2
B_GIVEN = 0.7 * B_TRUE  # given 30% low
D_TRUE = (B_TRUE - B_GIVEN).mT  # (1, 2): the input rows of the joint estimate
BOX = ta.InputGainSet.relative(B_GIVEN, 0.5)


def learning_identifier(batch_size=1):
    regressor = na2014.regressor().double()
    return ta.Identifier(torch.tensor(na2014.A, dtype=torch.float64), B_GIVEN, regressor,
                         k=1e-3, input_set=BOX, batch_size=batch_size)


def test_the_regression_holds_for_the_joint_estimate_to_second_order():
    """``y = C^T f_f + D^T u_f`` along an open-loop run of the paper's plant (true gain 2)."""
    def residual(dt, T=1.0):
        ident = learning_identifier()
        joint = torch.cat([C_TRUE().double(), D_TRUE])
        x = torch.tensor([[0.3, -0.2]], dtype=torch.float64)
        ident.start(x)
        worst = 0.0
        for i in range(round(T / dt)):
            u = torch.tensor([[np.sin(3 * i * dt)]], dtype=torch.float64)
            x = rk4_step(na2014.dynamics, x, u, dt)
            ident.update(x, u, dt)
            phi, y = ident.regression()
            worst = max(worst, (y - phi @ joint).abs().max().item())
        return worst

    coarse, fine = residual(2e-3), residual(1e-3)
    assert fine < 1e-4 and coarse / fine == pytest.approx(4.0, rel=0.1)


def test_the_control_with_b_hat_is_the_control_of_a_known_b_hat():
    """Certainty equivalence: with ``D_hat`` set, (18), (28) and the HJB sample are those of a
    controller given ``B_hat`` as its known matrix (the same ``C_hat``)."""
    torch.manual_seed(0)
    W = torch.tensor([[0.7, 0.2, 1.3]], dtype=torch.float64)
    ident = learning_identifier()
    D = torch.tensor([[0.1, 0.45]], dtype=torch.float64)
    with torch.no_grad():
        ident.C_hat.copy_(torch.cat([C_TRUE().double(), D])[None])
    critic = ta.Critic(na2014.critic_basis().double(), B_GIVEN, na2014.Q, na2014.R, W0=W)
    learnt = ta.TrackingController(ident, critic)
    B_hat = B_GIVEN + D.mT
    known = ta.TrackingController(
        ta.Identifier(na2014.A, B_hat, na2014.regressor().double(), k=1e-3,
                      C0=C_TRUE().double()),
        ta.Critic(na2014.critic_basis().double(), B_hat, na2014.Q, na2014.R, W0=W))
    x, xd, xd_dot = (torch.randn(4, 1, 2, dtype=torch.float64) for _ in range(3))
    for args in zip(x, xd, xd_dot):
        a, b = learnt(*args), known(*args)
        for name in ("u", "us", "ue", "xi", "target"):
            assert torch.allclose(getattr(a, name), getattr(b, name), rtol=1e-12, atol=1e-14)
    assert torch.equal(ident.B_hat[0], B_hat)


def test_the_law_projects_b_hat_into_its_box_exactly_and_the_controller_reports_it():
    """Regression data of a gain 4 (twice the truth) push ``B_hat`` past the box's top
    (``1.4 * 1.5 = 2.1``): the law holds that entry at 2.1 exactly, the known zero at zero."""
    ident = learning_identifier()
    law = ta.ParameterEstimationError([ident.C_hat], gain=1e4, **ident.bounds)
    joint = torch.cat([C_TRUE().double(), (2 * B_TRUE - B_GIVEN).mT])
    g = torch.Generator().manual_seed(0)
    for _ in range(200):
        phi = torch.randn(1, 4, generator=g, dtype=torch.float64)
        law.step(phi, phi @ joint, 1e-3)
    D, top = ident.C_hat[0, 3], ident.bounds["upper"][3]  # the input row; the box's top
    assert torch.equal(D, top) and top.tolist() == [0.0, pytest.approx(0.7, abs=1e-15)]
    assert ident.B_hat[0, :, 0].tolist() == pytest.approx([0.0, 2.1], abs=1e-15)
    assert ident.input_at_bound().tolist() == [True]
    critic = ta.Critic(na2014.critic_basis().double(), B_GIVEN, na2014.Q, na2014.R)
    sc = ta.SampledController(ta.TrackingController(ident, critic), law, None, 1e-3,
                              na2014.reference, watch_every=1, carry_over=True)
    sc(0.0, [0.5, -0.3])
    sc(1e-3, [0.5, -0.3])
    assert sc.counts["input_gain"] == 1 and sc.reports[-1].runs == (0,)


def test_a_learnt_input_needs_a_law_that_keeps_it_in_its_box():
    ident = learning_identifier()
    critic = ta.Critic(na2014.critic_basis().double(), B_GIVEN, na2014.Q, na2014.R)
    with pytest.raises(ValueError, match=r"\*\*identifier.bounds"):
        ta.SampledController(ta.TrackingController(ident, critic),
                             ta.ParameterEstimationError([ident.C_hat], gain=1.0), None, 1e-3,
                             na2014.reference)


@pytest.mark.parametrize("make, match", [
    (lambda: ta.InputGainSet([[1.0], [2.0]], [[0.5], [3.0]]), "lower must not exceed upper"),
    (lambda: ta.InputGainSet.relative(B_GIVEN, 1.0), "fraction must be below 1"),
    (lambda: ta.Identifier(na2014.A, B_GIVEN, na2014.regressor().double(), k=1e-3,
                           input_set=ta.InputGainSet([[0.0], [1.5]], [[0.0], [3.0]])),
     "must hold the nominal B"),
    (lambda: ta.Identifier(na2014.A, [[1.0, 0.0], [0.0, 0.1]], na2014.regressor().double(),
                           k=1e-3, input_set=ta.InputGainSet([[0.5, -0.2], [-0.2, 0.1]],
                                                             [[1.5, 0.2], [0.2, 0.3]])),
     "may hold a singular input matrix"),
    (lambda: ta.Identifier(na2014.A, lambda x: B_GIVEN.expand(x.shape[0], 2, 1),
                           na2014.regressor().double(), k=1e-3, input_set=BOX),
     "constant input matrix"),
])
def test_bad_input_sets_name_what_is_wrong(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_a_linear_plant_with_b_given_30_percent_low_reaches_the_riccati_cost():
    """``models.linear`` at n = 4, m = 2, 30 s (``benchmarks.input_gain``, one seed): the
    policy's cost within 0.1% of the Riccati cost with ``B`` learnt; 1.9% above it with the
    low ``B`` taken for the truth."""
    plant = linear.seeded(4, 2, 0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ta.ExcitationWarning)
        learnt, error, taken = input_gain.run(plant, 30.0, learn=True)
        nominal, _, _ = input_gain.run(plant, 30.0, learn=False)
    assert taken and learnt < 1e-3 and error < 1e-3
    assert nominal > 0.01


@pytest.mark.compiled
def test_the_compiled_sample_with_a_learnt_gain_is_the_eager_one():
    """The paper's plant, its gain 2 given as 1.4: 300 samples, compiled against eager."""
    from experiments.hil import rk4

    def sampled(compile):
        ident = learning_identifier()
        critic = ta.Critic(na2014.critic_basis().double(), B_GIVEN, na2014.Q, na2014.R,
                           W0=[1.0, 1.0, 1.0])
        law = ta.ParameterEstimationError([ident.C_hat], gain=350.0, **ident.bounds)
        return ta.SampledController(ta.TrackingController(ident, critic), law, None, 1e-3,
                                    na2014.reference, compile=compile)

    eager, compiled = sampled(False), sampled(True)
    x = np.array([0.5, -0.3])
    for i in range(300):
        u = eager(i * 1e-3, x)
        assert torch.allclose(compiled(i * 1e-3, x), u, rtol=1e-9, atol=1e-12), i
        x = rk4(x, float(u[0, 0]), 1e-3)
    assert torch.allclose(compiled.C_hat, eager.C_hat, rtol=1e-9, atol=1e-12)
