"""Exact optimal critics: linear plants (Riccati) and the Vamvoudakis-Lewis regulator (g(x))."""

import json
import math

import numpy as np
import pytest
import torch

import torchadp as ta
from experiments import scaling
from experiments import vl2010 as vl_experiment
from models import converse_hjb, linear, vl2010
from models.coupled_pendulums import CoupledPendulums, swinging_reference


def linear_controller(plant, W0, batch_size=1):
    ident = ta.Identifier(plant.A, plant.B, plant.regressor(), k=1e-3, C0=torch.tensor(plant.C),
                          batch_size=batch_size)
    critic = ta.Critic(plant.critic_basis(), plant.B, plant.Q, plant.R, W0=W0,
                       batch_size=batch_size)
    return ta.TrackingController(ident, critic)


@pytest.mark.parametrize("n, m", [(3, 3), (4, 2)])
def test_riccati_weights_solve_the_hjb_equation_of_seeded_plants(n, m):
    """At W* from the CARE, -Theta = W*^T Xi at every error, and ue is the LQR feedback."""
    plant = linear.seeded(n, m, seed=3)
    W = plant.critic_weights()
    controller = linear_controller(plant, W, batch_size=6)
    e = torch.randn(6, n, generator=torch.Generator().manual_seed(0))
    zero = torch.zeros(6, n)
    cs = controller(e, zero, zero)
    torch.testing.assert_close(cs.target, cs.xi @ W, rtol=1e-10, atol=1e-12)
    K = np.linalg.solve(plant.R, plant.B.T @ plant.riccati())
    torch.testing.assert_close(cs.ue, -e @ torch.tensor(K).T, rtol=1e-10, atol=1e-12)


def test_a_critic_started_at_the_riccati_weights_stays_there():
    """Probing on, Gamma2 = 1000, the model exact: W* is the law's fixed point at any dt."""
    plant = linear.seeded(3, seed=0)
    W = plant.critic_weights()
    controller = linear_controller(plant, W)
    law = ta.ParameterEstimationError([controller.critic.W_hat], gain=1000.0)
    probe = ta.SumOfSinusoids(2.0, (1, 3), n_frequencies=4, seed=1)
    tr = ta.simulate(plant.dynamics(), controller, None, law, torch.zeros(3), 1.0, 1e-3,
                     linear.sinusoidal_reference(3), probing=probe, excitation_watch=None)
    assert law.excitation().item() > 1e-6  # excited, so the law is not merely idle
    assert (tr.W_hat[:, 0] - W).norm(dim=-1).max() < 1e-10


def test_seeded_plants_are_reproducible_and_controllable():
    a, b = linear.seeded(8, 3, seed=5), linear.seeded(8, 3, seed=5)
    assert np.array_equal(a.A, b.A) and np.array_equal(a.C, b.C)
    P = a.riccati()
    assert np.linalg.eigvalsh(P).min() > 0
    assert np.linalg.eigvals(a.A + a.C.T - a.B @ np.linalg.solve(a.R, a.B.T @ P)).real.max() < 0
    with pytest.raises(ValueError, match="m must be"):
        linear.seeded(3, 4)


def vl_controller(W0=vl2010.W0, batch_size=1, C0=vl2010.C_TRUE):
    ident = ta.Identifier(vl2010.A, vl2010.input_gain, vl2010.regressor(), k=1e-3, C0=C0,
                          batch_size=batch_size)
    critic = ta.Critic(vl2010.critic_basis(), vl2010.input_gain, vl2010.Q, vl2010.R, W0=W0,
                       batch_size=batch_size)
    return ta.TrackingController(ident, critic)


def test_input_gain_control_against_the_hand_computed_one():
    """ue = -1/2 R^-1 g(x)^T grad Phi^T W = -(cos 2x1 + 2)(W2 x1 + 2 W3 x2) / 2; u* at W*."""
    W = torch.tensor([[0.3, -0.7, 1.2], [0.5, 0.0, 1.0]])
    controller = vl_controller(W0=W, batch_size=2)
    x = torch.tensor([[0.4, -1.5], [2.0, 3.0]])
    zero = torch.zeros(2, 2)
    cs = controller(x, zero, zero)
    s = torch.cos(2 * x[:, 0]) + 2
    torch.testing.assert_close(cs.ue[:, 0], -0.5 * s * (W[:, 1] * x[:, 0] + 2 * W[:, 2] * x[:, 1]))
    torch.testing.assert_close(cs.ue[1], vl2010.optimal_control(x)[1])
    # the HJB relation (33) is exact at W* with the g(x) dynamics in Xi
    torch.testing.assert_close(cs.target[1], cs.xi[1] @ W[1], rtol=1e-12, atol=1e-12)
    with pytest.raises(ValueError, match="input_matrix"):
        controller.critic.control(x)


def test_identifier_with_an_input_gain_learns_C():
    """The regression (11) with the filtered g(x) u: C_hat -> C on the V-L plant."""
    controller = vl_controller(W0=vl2010.W_STAR, C0=None)
    law = ta.ParameterEstimationError([controller.identifier.C_hat], gain=500.0)
    probe = ta.VamvoudakisLewisProbe((1, 1))
    tr = ta.simulate(vl2010.dynamics, controller, law, None, vl2010.X0, 2.0, 1e-3,
                     vl2010.reference, probing=probe, excitation_watch=None)
    assert (tr.C_hat[-1, 0] - torch.tensor(vl2010.C_TRUE)).norm() < 1e-4


def test_input_gain_is_checked():
    with pytest.raises(ValueError, match=r"B as a callable must map a \(B, 2\) state"):
        ta.Identifier(vl2010.A, lambda x: x, vl2010.regressor(), k=1e-3)
    ident = ta.Identifier(vl2010.A, vl2010.input_gain, vl2010.regressor(), k=1e-3)
    critic = ta.Critic(vl2010.critic_basis(), lambda x: vl2010.input_gain(x), vl2010.Q, vl2010.R)
    with pytest.raises(ValueError, match="same input gain"):
        ta.TrackingController(ident, critic)


def test_vl2010_experiment_reports_and_refuses_bad_flags(tmp_path):
    assert vl_experiment.main(["--T", "0.3", "--out", str(tmp_path), "--no-figures"]) == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["W_star"] == [0.5, 0.0, 1.0] and len(summary["W_hat"]) == 3
    assert summary["t_w_1pct_s"] is None  # 0.3 s is too short: reported as never
    assert 0 < summary["w_rel_err_final"] < 1
    assert summary["cost"] > 0 and summary["cost_over_optimal"] > -1
    # state-following kernels have no W*: judged by the run's cost alone
    assert vl_experiment.main(["--T", "0.3", "--basis", "staf", "--w0", "0.2", "--out",
                               str(tmp_path / "staf"), "--no-figures"]) == 0
    staf = json.loads((tmp_path / "staf" / "summary.json").read_text())
    assert staf["w_rel_err_final"] is None and len(staf["W_hat"]) == 3
    assert 0 < staf["cost"] < math.inf and staf["settings"]["basis"] == "staf"
    assert vl_experiment.main(["--dt", "-1", "--out", str(tmp_path / "bad")]) == 2
    assert not (tmp_path / "bad").exists()


@pytest.mark.parametrize("n, m, gain", [(4, 4, "state"), (6, 3, "state"), (5, 2, "constant")])
def test_converse_hjb_value_solves_its_hjb_equation(n, m, gain):
    """grad V* (F + g u*) + x^T Q x + u*^T R u* = 0 at random points, u* its minimiser."""
    plant = converse_hjb.seeded(n, m, seed=2, input_gain=gain, spread=0.5)
    x = 2 * torch.randn(500, n, generator=torch.Generator().manual_seed(1))
    u = plant.optimal_control(x)
    dV = 2 * x @ torch.tensor(plant.P)
    residual = ((dV * plant.dynamics()(x, u)).sum(-1) + (x @ torch.tensor(plant.Q) * x).sum(-1)
                + (u @ torch.tensor(plant.R) * u).sum(-1))
    assert residual.abs().max() < 1e-8 * (1 + plant.value(x).abs().max())
    # u* minimises the Hamiltonian: any other control costs more
    other = u + 0.1 * torch.randn(500, m, generator=torch.Generator().manual_seed(2))
    worse = ((dV * plant.dynamics()(x, other)).sum(-1) + (x * x).sum(-1)
             + (other @ torch.tensor(plant.R) * other).sum(-1))
    assert (worse > residual).all()
    # the identifier's model with the true C is the plant
    ident = ta.Identifier(plant.A, plant.input_gain(), plant.regressor(), k=1e-3, C0=plant.C)
    g = ident.input_matrix(x)
    torch.testing.assert_close(ident.drift(x) + ident.input_effect(u, g), plant.dynamics()(x, u))
    torch.testing.assert_close(plant.dynamics()(x, 0 * u) - x @ torch.tensor(plant.A).T,
                               plant.unknown_part(x))


def test_converse_hjb_constant_gain_is_nonlinear_with_a_linear_optimal_policy():
    plant = converse_hjb.seeded(4, seed=1, input_gain="constant")
    x = torch.randn(50, 4, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    F = plant.dynamics()
    zero = torch.zeros(50, 4, dtype=torch.float64)
    assert (F(2 * x, zero) - 2 * F(x, zero)).abs().max() > 1e-2  # not linear
    K = torch.tensor(np.linalg.solve(plant.R, plant.B0.T @ plant.P))
    torch.testing.assert_close(plant.optimal_control(x), -x @ K.T)


def test_converse_hjb_policy_regret_is_zero_at_the_optimum_and_positive_elsewhere():
    plant = converse_hjb.seeded(4, seed=0, spread=0.5)
    W = plant.critic_weights()
    assert abs(plant.policy_regret(W)) < 1e-6
    assert 0.01 < plant.policy_regret(1.3 * W) < plant.policy_regret(2.0 * W)
    # several policies in one batch: each one's regret, as alone
    assert plant.policy_regret(torch.stack([1.3 * W, 2.0 * W])) == pytest.approx(
        [plant.policy_regret(1.3 * W), plant.policy_regret(2.0 * W)], rel=1e-12)
    # V*(x(T)) as the tail: a short horizon scores the optimum as a long one does
    assert abs(plant.policy_regret(W, T=1.0)) < 1e-6
    with pytest.raises(ValueError, match="spread"):
        converse_hjb.seeded(4, spread=-1.0)
    with pytest.raises(ValueError, match="input_gain"):
        converse_hjb.seeded(4, input_gain="x")


def test_coupled_pendulums_dynamics_and_reference():
    """The equations written out for the middle and end pendulums; the reference is a
    trajectory of theta' = omega, and its derivative is the reference's own."""
    plant = CoupledPendulums(pendulums=3, a=9.0, c=0.3, k=2.0, b=1.5)
    x = torch.tensor([[0.1, -0.2, 0.3, 0.4, -0.5, 0.6]], dtype=torch.float64)
    u = torch.tensor([[1.0, -2.0, 0.5]], dtype=torch.float64)
    th, om = x[0, 0::2], x[0, 1::2]
    accel = -9.0 * torch.sin(th) - 0.3 * om + 1.5 * u[0] + 2.0 * torch.stack([
        th[1] - th[0], th[0] - 2 * th[1] + th[2], th[1] - th[2]])
    expected = torch.stack([om, accel], -1).flatten()[None]
    torch.testing.assert_close(plant.dynamics()(x, u), expected)
    torch.testing.assert_close(plant.regressor()(x) @ torch.tensor(plant.C),
                               plant.unknown_part(x))
    reference = swinging_reference(3)
    t = torch.linspace(0, 3, 7, dtype=torch.float64)
    xd, dxd = reference(t)
    torch.testing.assert_close(dxd[:, 0::2], xd[:, 1::2])
    h = 1e-5
    fd = (reference(t + h)[0] - reference(t - h)[0]) / (2 * h)
    torch.testing.assert_close(dxd, fd, rtol=0, atol=1e-8)
    # the linearisation with the true parameters is the Jacobian at rest
    J = torch.func.jacrev(lambda z: plant.dynamics()(z[None], torch.zeros(1, 3,
                                                     dtype=torch.float64))[0])(x[0] * 0)
    torch.testing.assert_close(J, torch.tensor(plant.linearised(k_guess=2.0, c_guess=0.3)))


def test_scaling_experiment_writes_its_rows(tmp_path):
    assert scaling.main(["--n", "2", "--converse-n", "2", "--T", "0.2", "--out", str(tmp_path),
                         "--no-figures"]) == 0
    rows = json.loads((tmp_path / "summary.json").read_text())["rows"]
    assert [(r["plant"], r["n"], r["l"]) for r in rows] == [("linear", 2, 3),
                                                            ("converse-hjb", 2, 3)]
    assert set(scaling.ROW_KEYS) <= set(rows[0])
    assert rows[0]["t_w_1e_2_s"] is None and rows[0]["diverged"] is None
    assert scaling.main(["--n", "0", "--out", str(tmp_path / "bad")]) == 2
    assert not (tmp_path / "bad").exists()
    args = scaling.build_parser().parse_args(["--critic-gate", "none"])
    assert args.critic_gate is None  # the critic learning from t = 0
    assert scaling.main(["--critic-gate", "-1", "--out", str(tmp_path / "bad")]) == 2
