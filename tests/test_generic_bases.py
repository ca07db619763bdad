"""Generic bases in place of the true regressor: exact recovery where the span holds it."""

import json

import pytest
import torch

import torchadp as ta
from experiments import generic_bases as gb
from models import na2014
from torchadp.bases import Polynomial
from torchadp.runtime.step import rk4_step


def test_a_polynomial_basis_recovers_a_polynomial_plant():
    """``f_true = [x1^2, x1 x2, x2^3]`` lies in the span of all monomials up to degree 3."""
    basis = Polynomial(2, degree=3, min_degree=0)
    names = basis.feature_names(["x1", "x2"])
    C = torch.zeros(basis.n_features, 2)
    C[names.index("x1^2"), 1] = -0.4
    C[names.index("x1 x2"), 0] = 0.3
    C[names.index("x2^3"), 1] = -0.2
    A = torch.tensor([[-1.0, 1.0], [-0.5, -1.0]])
    B = torch.eye(2)

    def plant(x, u):
        return x @ A.T + u @ B.T + basis(x) @ C

    ident = ta.Identifier(A, B, basis, k=1e-3)
    law = ta.ParameterEstimationError([ident.C_hat], gain=2000.0)
    dt, x = 2e-3, torch.tensor([[0.5, -0.5]])
    ident.start(x)
    law.step(*ident.regression(), dt)
    for i in range(round(20.0 / dt)):
        t = i * dt
        u = torch.tensor([[1.5 * (torch.sin(torch.tensor(1.1 * t)) + torch.sin(torch.tensor(3.7 * t))),
                           1.5 * (torch.cos(torch.tensor(2.3 * t)) + torch.sin(torch.tensor(0.7 * t)))]])
        x = rk4_step(plant, x, u, dt)
        ident.update(x, u, dt)
        law.step(*ident.regression(), dt)
    assert (ident.C_hat[0] - C).abs().max() < 1e-3


def test_heldout_error_is_zero_for_the_true_model_and_not_for_a_wrong_one():
    settings = {**gb.DEFAULTS, "heldout_T": 0.5}
    reg, _ = gb.regressor("exact", 3)
    C = torch.tensor(na2014.C_TRUE, dtype=torch.float64)
    assert gb.heldout_error(reg, C, settings) < 1e-12
    assert gb.heldout_error(reg, torch.zeros_like(C), settings) > 0.1


def test_centred_rbf_has_zero_value_and_gradient_at_the_origin():
    basis = gb.centred_rbf()
    zero = torch.zeros(1, 2, dtype=torch.float64)
    assert basis(zero).abs().max() < 1e-15 and basis.jacobian(zero).abs().max() < 1e-15
    assert basis(torch.full((1, 2), 0.3, dtype=torch.float64)).abs().max() > 1e-3


def test_policy_cost_in_a_basis_equals_the_closed_form():
    W = torch.tensor([na2014.W_BEST, [0.5, 0.3, 2.0]], dtype=torch.float64)
    with torch.inference_mode():  # 5 s: both closed loops admissible by then, J finite
        J = na2014.policy_cost(W, horizon=5.0)[0]
        J_basis = na2014.policy_cost(W, horizon=5.0,
                                     basis=Polynomial(2, 2, min_degree=2).double())[0]
    assert torch.isfinite(J).all()
    torch.testing.assert_close(J_basis, J, rtol=1e-12, atol=0)
    assert float(J[0]) == pytest.approx(na2014.J_BEST, rel=1e-6)  # the rest of 10 s is < 1e-6


@pytest.mark.parametrize("argv,flag", [(["--basis", "rbf", "--features", "10"], "--features"),
                                       (["--features", "25"], "--features"),
                                       (["--basis", "poly", "--features", "11"], "--features"),
                                       (["--basis", "rff"], "--features"),
                                       (["--T", "0"], "--T")])
def test_bad_flags_name_themselves_and_leave_nothing(refused, argv, flag):
    refused(gb.main, argv, flag)


def test_one_row_writes_its_figures(tmp_path):
    out = tmp_path / "one"
    assert gb.main(["--basis", "rff", "--features", "20", "--T", "0.3", "--heldout-T", "0.3",
                    "--out", str(out), "--no-figures"]) == 0
    row, = json.loads((out / "summary.json").read_text())["rows"]
    assert row["basis"] == "rff" and row["features"] == 20 and row["gamma1"] == 350.0 * 10
    for key in ("heldout_rel_err", "e_rms_last_5s", "cost", "wall_s", "lambda_min_P1",
                "excited_directions"):
        assert row[key] >= 0
    assert (out / "tb" / "rff-20").is_dir()
