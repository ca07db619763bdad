"""Every adaptive law against one contract, and each baseline against its own exact truth."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
import scipy.linalg
import torch

import problems
import torchadp as ta
from torchadp.optim import (AdaptiveLaw, NormalisedGradient, ObserverGradient,
                            ParameterEstimationError, RecursiveLeastSquares)

THETA = torch.tensor([[2.0, -0.5], [-1.0, 0.3], [0.5, 1.2]], dtype=torch.float64)  # (p, n)
A_KNOWN = torch.tensor([[-4.0, 0.4], [-0.3, -3.0]], dtype=torch.float64)


def _phi(t, B):
    """A persistently exciting regressor, a phase shift per run: ``(B, 3)``."""
    s = torch.arange(B, dtype=torch.float64)[:, None] * 0.3
    t = t + s
    return torch.cat([torch.sin(t), torch.cos(3 * t), torch.sin(0.7 * t + 1)], dim=1)


class Regression:
    """Samples of ``y = THETA^T phi(t)``."""

    def __init__(self, B):
        self.B = B

    def sample(self, law, t, dt):
        phi = _phi(t, self.B)
        return phi, phi @ THETA


class Plant:
    """Samples of ``x' = A x + C^T f(x) + u`` with ``f(x) = [x1, x2, sin(x1)]`` (RK4, fine step)."""

    def __init__(self, B):
        self.B, self.x = B, torch.full((B, 2), 0.5, dtype=torch.float64)
        self.u = torch.zeros(B, 2, dtype=torch.float64)

    @staticmethod
    def f(x):
        return torch.cat([x, torch.sin(x[:, :1])], dim=1)

    def rhs(self, x):
        return x @ A_KNOWN.T + self.f(x) @ THETA + self.u

    def sample(self, law, t, dt):
        if t > 0:  # the plant moves over the interval with u held, then is sampled
            h = dt / 4
            for _ in range(4):
                k1 = self.rhs(self.x)
                k2 = self.rhs(self.x + 0.5 * h * k1)
                k3 = self.rhs(self.x + 0.5 * h * k2)
                k4 = self.rhs(self.x + h * k3)
                self.x = self.x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        held = self.u
        s = torch.arange(self.B, dtype=torch.float64) * 0.7 + t  # a phase shift per run
        self.u = 4 * torch.stack([torch.sin(2 * s) + torch.sin(5.1 * s),
                                  torch.cos(1.3 * s) + torch.cos(3.7 * s + 1)], 1)
        return self.f(self.x), torch.cat([self.x, held], dim=1)


#: every law, its synthetic problem, a gain that converges, a horizon and the tolerance there
LAWS = {
    "pee": (lambda th, g: ParameterEstimationError([th], gain=g), Regression, 50.0, 10.0, 1e-6),
    "gradient": (lambda th, g: NormalisedGradient([th], gain=g), Regression, 20.0, 60.0, 1e-6),
    "rls": (lambda th, g: RecursiveLeastSquares([th], gain=g), Regression, 10.0, 30.0, 1e-3),
    # the output-error law is slow on this plant (f's entries x1, sin(x1) are near collinear)
    "observer": (lambda th, g: ObserverGradient([th], gain=g, A=A_KNOWN, observer_gain=5.0),
                 Plant, 20.0, 150.0, 1e-2),
}


def _run(name, B=2, gain=None, T=None, dt=1e-2, law=None, problem=None, start=0):
    make, kind, g, horizon, _ = LAWS[name]
    theta = torch.zeros(B, 3, 2)
    law = law or make(theta, g if gain is None else gain)
    problem = problem or kind(B)
    steps = round((horizon if T is None else T) / dt)
    for i in range(start, start + steps + 1):
        law.step(*problem.sample(law, i * dt, dt), dt=dt)
    return law, problem


@pytest.mark.parametrize("name", LAWS)
def test_law_converges_to_the_truth(name):
    law, _ = _run(name)
    tol = LAWS[name][4]
    err = (law.estimate - THETA).flatten(1).norm(dim=1) / THETA.norm()
    assert isinstance(law, AdaptiveLaw)
    assert (err < tol).all(), err


@pytest.mark.parametrize("name", LAWS)
def test_per_run_gains_are_independent_runs(name):
    g = LAWS[name][2]
    swept, _ = _run(name, B=2, gain=[g, 2 * g], T=2.0)
    for b, gain in enumerate((g, 2 * g)):
        single, _ = _run(name, B=2, gain=gain, T=2.0)
        torch.testing.assert_close(swept.estimate[b], single.estimate[b], rtol=0, atol=1e-12)


@pytest.mark.parametrize("name", LAWS)
def test_update_mask_holds_estimates_and_state_dict_resumes_exactly(name):
    law, problem = _run(name, B=2, T=1.0)
    frozen = law.estimate[1].clone()
    dt = 1e-2
    law.step(*problem.sample(law, 1.01, dt), dt=dt, update=torch.tensor([True, False]))
    assert torch.equal(law.estimate[1], frozen)
    # a copy of the estimate and the law's state_dict continue exactly as the original
    make, kind, g = LAWS[name][:3]
    theta2 = law.estimate.clone()
    twin = make(theta2, g)
    twin.load_state_dict(copy.deepcopy(law.state_dict()))
    problem2 = copy.deepcopy(problem)
    _run(name, law=law, problem=problem, T=0.5, start=102)
    _run(name, law=twin, problem=problem2, T=0.5, start=102)
    assert torch.equal(law.estimate, twin.estimate)


@pytest.mark.parametrize("name", LAWS)
def test_interval_function_is_pure(name):
    law, problem = _run(name, B=2, T=0.2)
    f = law.interval_function(1e-2)
    state = {k: v.clone() for k, v in law.state[law.estimate].items() if k in law.STATE}
    before = {k: v.clone() for k, v in state.items()}
    theta = law.estimate.clone()
    sample = ta.optim.regression_sample(*problem.sample(law, 0.21, 1e-2))
    new_state, new = f(state, sample, theta)
    assert all(torch.equal(state[k], before[k]) for k in state)
    assert torch.equal(theta, law.estimate) and not torch.equal(new, theta)
    assert set(new_state) == set(law.STATE)
    # restarting keeps the estimate
    law.restart(torch.tensor([True, False]))
    assert torch.equal(law.estimate, theta)


@pytest.mark.parametrize("name", LAWS)
@pytest.mark.parametrize("gain", [0.0, -1.0, math.inf, [1.0, -2.0], [1.0, 2.0, 3.0]])
def test_bad_gain_is_refused_by_name(name, gain):
    with pytest.raises(ValueError, match="gain"):
        LAWS[name][0](torch.zeros(2, 3, 2), gain)


def test_normalised_gradient_step_is_the_exact_solution():
    """Over one interval the law is linear in theta: compare with the matrix exponential."""
    theta = torch.randn(1, 3, 2, generator=torch.Generator().manual_seed(0))
    law = NormalisedGradient([theta], gain=7.0)
    s0, s1 = torch.tensor([[0.3, -1.0, 0.5]]), torch.tensor([[0.5, -0.8, 0.2]])
    y0, y1 = torch.tensor([[1.0, -0.2]]), torch.tensor([[0.6, 0.1]])
    law.step(s0, y0, dt=0.05)
    start = theta.clone()
    law.step(s1, y1, dt=0.05)
    s, y = ((s0 + s1) / 2)[0].numpy(), ((y0 + y1) / 2)[0].numpy()
    rate = 7.0 / (1 + s @ s) ** 2
    M = -rate * np.outer(s, s)
    E = scipy.linalg.expm(M * 0.05)
    # theta' = M theta + rate s y^T: theta(h) = E theta0 + M^+ (E - I) rate s y^T (on span s)
    fixed = np.outer(s, y) / (s @ s)  # the particular solution along s
    expected = E @ (start[0].numpy() - fixed) + fixed
    expected += (np.eye(3) - np.outer(s, s) / (s @ s)) @ (start[0].numpy() - expected)
    np.testing.assert_allclose(theta[0].numpy(), expected, atol=1e-12)


def test_rls_without_forgetting_is_the_least_squares_estimate():
    """With ``beta0 = 0``, ``nu = 0``: ``theta_N = (Gamma0^-1 + sum h phi phi^T)^-1 (...)``."""
    B, dt, g = 1, 0.01, 3.0
    theta = torch.zeros(B, 3, 2)
    law = RecursiveLeastSquares([theta], gain=g, forgetting=0.0, normalisation=0.0)
    samples = [Regression(B).sample(law, i * dt, dt) for i in range(301)]
    noise = torch.Generator().manual_seed(1)
    samples = [(phi, y + 0.1 * torch.randn(y.shape, generator=noise)) for phi, y in samples]
    for phi, y in samples:
        law.step(phi, y, dt)
    info = torch.eye(3) / g
    rhs = torch.zeros(3, 2)
    for (p0, y0), (p1, y1) in zip(samples, samples[1:]):
        phi, y = ((p0 + p1) / 2)[0], ((y0 + y1) / 2)[0]
        info += dt * torch.outer(phi, phi)
        rhs += dt * torch.outer(phi, y)
    torch.testing.assert_close(theta[0], torch.linalg.solve(info, rhs), rtol=0, atol=1e-10)


def test_rls_covariance_stays_within_its_bound_and_restart_resets_it():
    law, problem = _run("rls", B=2, T=1.0)
    bound = 10 * 3 * LAWS["rls"][2]
    # no excitation: the covariance winds up, but only to the bound
    zero = torch.zeros(2, 3)
    for i in range(3000):
        law.step(zero, torch.zeros(2, 2), dt=1e-2)
    trace = law.state[law.estimate]["covariance"].diagonal(dim1=-2, dim2=-1).sum(-1)
    assert (trace <= bound * (1 + 1e-9)).all() and (trace > 0.9 * bound).all()
    law.restart(torch.tensor([True, False]))
    cov = law.state[law.estimate]["covariance"]
    torch.testing.assert_close(cov[0], torch.eye(3) * LAWS["rls"][2])
    assert cov[1].trace() > 0.9 * bound
    with pytest.raises(ValueError, match="bound"):
        RecursiveLeastSquares([torch.zeros(1, 3, 2)], gain=1.0, bound=2.0)


def test_observer_needs_a_stable_observer_and_a_matrix_estimate():
    with pytest.raises(ValueError, match="observer_gain"):
        ObserverGradient([torch.zeros(1, 3, 2)], gain=1.0, A=torch.eye(2), observer_gain=0.5)
    with pytest.raises(ValueError, match="C_hat"):
        ObserverGradient([torch.zeros(1, 3)], gain=1.0, A=torch.eye(2))
    with pytest.raises(ValueError, match="A must"):
        ObserverGradient([torch.zeros(1, 3, 2)], gain=1.0, A=torch.eye(3))


def test_the_critic_gate_needs_the_pee_identifier_law():
    controller, critic_law = problems.linear_setup()
    law = RecursiveLeastSquares([controller.identifier.C_hat], gain=1.0)
    with pytest.raises(ValueError, match="critic_gate needs a ParameterEstimationError"):
        ta.OnlineLoop(problems.linear_plant(), controller, law, critic_law, [0.5, 0.0], 0.1,
                      1e-3, problems.zero_reference(), critic_gate=1e-3)


def test_infinite_projection_bounds_are_no_bounds_and_stay_finite_constants():
    """An infinite bound entry leaves that weight free; the law holds it as a finite constant
    (a compiled graph's C++ code does not take infinite constants)."""
    free, _ = _run("pee", T=1.0)
    law = ParameterEstimationError([torch.zeros(2, 3, 2)], gain=50.0,
                                   lower=[[-math.inf, -math.inf]] * 3, upper=math.inf)
    bounded, _ = _run("pee", law=law, T=1.0)
    assert torch.equal(bounded.estimate, free.estimate)
    lower = law.interval_function(1e-2).keywords["lower"]
    assert torch.isfinite(lower).all() and lower.max() == torch.finfo(lower.dtype).min
