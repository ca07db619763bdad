"""Bad input gets a ValueError at the boundary that names the argument, its value and what was expected."""

import pytest
import torch

import torchadp as ta
from models import na2014
from problems import paper_setup
from torchadp.bases import Polynomial

A, B, Q, R = na2014.A, na2014.B, na2014.Q, na2014.R


def identifier(**change):
    kwargs = dict(A=A, B=B, regressor=na2014.regressor(), k=1e-3)
    kwargs.update(change)
    return ta.Identifier(**kwargs)


def critic(**change):
    kwargs = dict(basis=na2014.critic_basis(), B=B, Q=Q, R=R)
    kwargs.update(change)
    return ta.Critic(**kwargs)


def simulate(**change):
    controller, id_law, critic_law = paper_setup()
    kwargs = dict(plant=na2014.dynamics, controller=controller, identifier_law=id_law,
                  critic_law=critic_law, x0=[0.0, 0.0], T=0.01, dt=1e-3,
                  reference=na2014.reference)
    kwargs.update(change)
    return ta.simulate(**kwargs)


def law(**change):
    kwargs = dict(params=[torch.zeros(1, 3, 2)], gain=1.0)
    kwargs.update(change)
    return ta.ParameterEstimationError(**kwargs)


nan, inf = float("nan"), float("inf")
CASES = [
    # (what, build, the message must contain these)
    ("A not square", lambda: identifier(A=[[1.0, 2.0]]), ["A must be square", "(1, 2)"]),
    ("A non-finite", lambda: identifier(A=[[nan, 0.0], [0.0, 1.0]]), ["A must be finite"]),
    ("B rows", lambda: identifier(B=[[1.0], [0.0], [0.0]]), ["B must have shape (2, ?)", "(3, 1)"]),
    ("C0 shape", lambda: identifier(C0=[[0.0, 0.0]]), ["C0 must have shape (3, 2)", "(1, 2)"]),
    ("regressor size", lambda: identifier(regressor=Polynomial(3, 1)),
     ["regressor takes 3 inputs", "n = 2"]),
    ("k zero", lambda: identifier(k=0.0), ["k must be", "> 0", "0.0"]),
    ("k nan", lambda: identifier(k=nan), ["k must be", "nan"]),
    ("critic basis size", lambda: critic(basis=Polynomial(3, 2)), ["basis takes 3 inputs"]),
    ("Q not PD", lambda: critic(Q=[[1.0, 0.0], [0.0, -2.0]]),
     ["Q must be symmetric positive definite", "-2.0"]),
    ("Q not symmetric", lambda: critic(Q=[[1.0, 0.3], [0.0, 1.0]]), ["Q must be symmetric"]),
    ("Q shape", lambda: critic(Q=[[1.0]]), ["Q must have shape (2, 2)", "(1, 1)"]),
    ("R zero", lambda: critic(R=[[0.0]]), ["R must be symmetric positive definite", "0.0"]),
    ("R shape", lambda: critic(R=[[1.0, 0.0], [0.0, 1.0]]), ["R must have shape (1, 1)"]),
    ("W0 shape", lambda: critic(W0=[1.0, 1.0]), ["W0 must have shape (3,)", "(2,)"]),
    ("W0 inf", lambda: critic(W0=[1.0, inf, 1.0]), ["W0 must be finite"]),
    ("gain zero", lambda: law(gain=0.0), ["gain must be", "> 0", "0.0"]),
    ("gain nan", lambda: law(gain=nan), ["gain must be", "nan"]),
    ("gain not PD", lambda: law(gain=[[1.0, 0, 0], [0, -1.0, 0], [0, 0, 1.0]]),
     ["gain must be symmetric positive definite"]),
    ("ell negative", lambda: law(ell=-1.0), ["ell must be", "-1.0"]),
    ("T zero", lambda: simulate(T=0.0), ["T must be", "0.0"]),
    ("T inf", lambda: simulate(T=inf), ["T must be", "inf"]),
    ("dt negative", lambda: simulate(dt=-1e-3), ["dt must be", "-0.001"]),
    ("x0 shape", lambda: simulate(x0=[0.0, 0.0, 0.0]), ["x0 must have shape (2,) or (1, 2)", "(3,)"]),
    ("x0 dtype", lambda: simulate(x0=torch.zeros(2, dtype=torch.float32)),
     ["x0 is torch.float32", "controller is torch.float64"]),
    ("reference derivative shape",
     lambda: simulate(reference=lambda t: (torch.zeros(len(t), 2), torch.zeros(len(t), 3))),
     ["reference must be vectorised", "(11, 2) or (11, 1, 2)", "xd_dot has shape (11, 3)"]),
    ("noise shape", lambda: simulate(measurement_noise=lambda t: torch.zeros(1, 3)),
     ["measurement_noise(t) must give a (1, 2)"]),
    ("noise dtype", lambda: simulate(measurement_noise=lambda t: torch.zeros(1, 2, dtype=torch.float32)),
     ["measurement_noise(t) must give a (1, 2) torch.float64", "torch.float32"]),
    ("critic_gate", lambda: simulate(critic_gate=0.0), ["critic_gate must be", "0.0"]),
    ("bound", lambda: ta.FaultGuard(state_bound=-1.0), ["state_bound must be", "-1.0"]),
    ("on_fault", lambda: ta.FaultGuard(on_fault="ignore"), ["on_fault must be", "'ignore'"]),
    ("checkpoint_every without path", lambda: simulate(checkpoint_every=1.0),
     ["checkpoint_every needs a checkpoint_path"]),
    ("basis of another dtype",
     lambda: ta.Critic(ta.bases.GaussianRBF([[0.0, 0.0], [1.0, 0.5]]),
                       torch.tensor(B, dtype=torch.float32), Q, R),
     ["basis maps torch.float32 on cpu to torch.float64", "move it"]),
    ("mixed dtypes", lambda: ta.TrackingController(
        identifier(), ta.Critic(na2014.critic_basis().float(), torch.tensor(B, dtype=torch.float32),
                                Q, R)),
     ["critic and identifier must share dtype and device", "torch.float32"]),
]


@pytest.mark.parametrize("build,words", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_bad_input_names_the_argument(build, words):
    assert len(CASES) >= 20
    with pytest.raises(ValueError) as info:
        build()
    for word in words:
        assert word in str(info.value), (word, str(info.value))


def test_too_coarse_a_step_for_the_filter_warns():
    with pytest.warns(UserWarning, match="dt = 0.005 is more than twice the filter constant"):
        simulate(dt=5e-3, T=0.02)
