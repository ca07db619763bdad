"""Exact optimal critics: linear plants (Riccati) and the Vamvoudakis-Lewis regulator (g(x))."""

import json

import numpy as np
import pytest
import torch

import torchadp as ta
from experiments import scaling
from experiments import vl2010 as vl_experiment
from models import converse_hjb, linear, vl2010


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
    assert vl_experiment.main(["--dt", "-1", "--out", str(tmp_path / "bad")]) == 2
    assert not (tmp_path / "bad").exists()


@pytest.mark.parametrize("n, m", [(4, 4), (6, 3)])
def test_converse_hjb_value_solves_its_hjb_equation(n, m):
    """grad V* (F + g u*) + x^T Q x + u*^T R u* = 0 at random points, u* its minimiser."""
    plant = converse_hjb.seeded(n, m, seed=2)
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
