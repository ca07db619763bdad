"""Critic, HJB regression and tracking control against exact truths."""

import numpy as np
import pytest
import torch

import torchadp as ta
from models import na2014
from problems import (LIN_A, LIN_B, linear_plant, linear_setup, riccati,
                      zero_reference)
from torchadp.bases import Polynomial


def test_control_of_the_paper_basis():
    """Phi = [e1^2, e1 e2, e2^2], B = [0; 2], R = 1: ue = -(W2 e1 + 2 W3 e2)."""
    critic = ta.Critic(na2014.critic_basis(), na2014.B, na2014.Q, na2014.R,
                       W0=[[0.3, -0.7, 1.2], [0.5, 0.0, 1.0]], batch_size=2)
    e = torch.tensor([[0.4, -1.5], [2.0, 3.0]])
    W = critic.W_hat
    want = -(W[:, 1] * e[:, 0] + 2 * W[:, 2] * e[:, 1])
    torch.testing.assert_close(critic.control(e)[:, 0], want)
    torch.testing.assert_close(critic.value(e), (na2014.critic_basis()(e) * W).sum(-1))
    # at W*, the paper's (44): ue* = -2 e2 and V* = 0.5 e1^2 + e2^2
    torch.testing.assert_close(critic.control(e)[1, 0], -2 * e[1, 1])
    torch.testing.assert_close(critic.value(e)[1], na2014.value(e)[1])


@pytest.mark.parametrize("n", [2, 3])
def test_hjb_relation_is_exact_at_the_riccati_weights(n):
    """For x' = A x + B u and V = e^T P e (Riccati), -Theta = W^T Xi at every e (eq. (33))."""
    rng = np.random.default_rng(n)
    A = rng.normal(size=(n, n)).tolist() if n == 3 else LIN_A
    B = rng.normal(size=(n, 1)).tolist() if n == 3 else LIN_B
    Qm, Rm = np.diag(np.arange(1.0, n + 1)), np.array([[2.0]])
    P, W = riccati(A, B, Qm, Rm)
    ident = ta.Identifier(A, B, Polynomial(n, 1), k=1e-3)
    critic = ta.Critic(Polynomial(n, degree=2, min_degree=2), B, Qm, Rm, W0=W, batch_size=1)
    controller = ta.TrackingController(ident, critic)
    for seed in range(5):
        e = torch.randn(1, n, generator=torch.Generator().manual_seed(seed))
        cs = controller(e, torch.zeros(1, n), torch.zeros(1, n))
        torch.testing.assert_close(cs.target, cs.xi @ W, rtol=1e-10, atol=1e-12)
        # and ue is the LQR feedback -R^-1 B^T P e
        K = torch.linalg.solve(torch.tensor(Rm), torch.tensor(B).T @ P)
        torch.testing.assert_close(cs.ue, -e @ K.T, rtol=1e-10, atol=1e-12)


def test_critic_learns_the_riccati_solution():
    """Linear plant, known model, measurement noise as probing: W_hat -> Riccati weights."""
    controller, law = linear_setup(batch_size=2, W0=(1.0, 0.0, 1.0), gamma2=2000.0)
    noise = ta.HeldUniformNoise(0.5, 1e-2, 100.0, (2, 2), seed=0)
    tr = ta.simulate(linear_plant(), controller, None, law, [1.0, 0.0], 6.0, 1e-3,
                     zero_reference(), measurement_noise=noise)
    _, W = riccati()
    start = (torch.tensor([1.0, 0.0, 1.0]) - W).norm()
    assert ((tr.W_hat[-1] - W).norm(dim=-1) < 0.02 * start).all()


def test_a_sample_without_its_hjb_part_gives_the_same_control():
    ident = ta.Identifier(na2014.A, na2014.B, na2014.regressor(), k=1e-3, batch_size=3)
    critic = ta.Critic(na2014.critic_basis(), na2014.B, na2014.Q, na2014.R, batch_size=3)
    controller = ta.TrackingController(ident, critic)
    xd, xd_dot = na2014.reference(torch.linspace(0, 2, 3))
    x = xd + torch.randn(3, 2)
    full = controller(x, xd, xd_dot, hold=1e-3)
    bare = controller(x, xd, xd_dot, hold=1e-3, hjb=False)
    assert full.xi.shape == (3, 3) and bare.xi is None and bare.target is None
    assert torch.equal(bare.u, full.u) and torch.equal(bare.ue, full.ue)


def test_steady_state_control_makes_the_reference_an_equilibrium():
    """With C_hat = C: plant(xd, us) = xd' whenever eps_phi = 0 ((18), (19))."""
    ident = ta.Identifier(na2014.A, na2014.B, na2014.regressor(), k=1e-3, C0=na2014.C_TRUE,
                          batch_size=50)
    critic = ta.Critic(na2014.critic_basis(), na2014.B, na2014.Q, na2014.R, batch_size=50)
    controller = ta.TrackingController(ident, critic)
    xd, xd_dot = na2014.reference(torch.linspace(0, 7, 50))
    us = controller.steady_state(xd, xd_dot)
    torch.testing.assert_close(na2014.dynamics(xd, us), xd_dot, rtol=1e-12, atol=1e-12)
    # full-rank B: any reference, any drift
    B = [[1.0, 0.5], [0.0, 2.0]]
    ident = ta.Identifier(na2014.A, B, na2014.regressor(), k=1e-3, C0=na2014.C_TRUE)
    critic = ta.Critic(na2014.critic_basis(), B, na2014.Q, np.eye(2))
    xd, xd_dot = torch.randn(1, 2), torch.randn(1, 2)
    us = ta.TrackingController(ident, critic).steady_state(xd, xd_dot)
    torch.testing.assert_close(ident.drift(xd) + us @ torch.tensor(B).T, xd_dot)


BAD = [
    (dict(Q=[[1.0, 0.0], [0.0, -1.0]]), "Q must be symmetric positive definite"),
    (dict(Q=[[1.0, 0.5], [0.0, 1.0]]), "Q must be symmetric"),
    (dict(Q=[[1.0]]), "Q must have shape \\(2, 2\\)"),
    (dict(R=[[0.0]]), "R must be symmetric positive definite"),
    (dict(R=[[float("inf")]]), "R must be finite"),
    (dict(W0=[1.0, 1.0]), "W0 must have shape"),
    (dict(W0=[1.0, float("nan"), 1.0]), "W0 must be finite"),
    (dict(basis=Polynomial(3, 2)), "basis takes 3 inputs"),
    (dict(basis="poly"), "basis must be a Basis"),
]


@pytest.mark.parametrize("change,message", BAD, ids=[m for _, m in BAD])
def test_bad_settings_raise(change, message):
    kwargs = dict(basis=na2014.critic_basis(), B=na2014.B, Q=na2014.Q, R=na2014.R)
    kwargs.update(change)
    with pytest.raises(ValueError, match=message):
        ta.Critic(**kwargs)


def test_controller_checks_its_parts():
    ident = ta.Identifier(na2014.A, na2014.B, na2014.regressor(), k=1e-3, batch_size=2)
    with pytest.raises(ValueError, match="same batch_size"):
        ta.TrackingController(ident, ta.Critic(na2014.critic_basis(), na2014.B, na2014.Q,
                                               na2014.R))
    with pytest.raises(ValueError, match="critic.B must equal identifier.B"):
        ta.TrackingController(ident, ta.Critic(na2014.critic_basis(), [[1.0], [0.0]], na2014.Q,
                                               na2014.R, batch_size=2))



def critic_weights_along_a_given_trajectory(dt, T=2.0, gamma2=1000.0):
    """W_hat(T) of the critic alone, on a plant that ignores u (so no hold effects).

    The error follows ``e' = M e`` (a decaying rotation) whatever the
    control, so the continuous-time critic, (34)-(38) with ``Xi``, ``Theta``
    functions of ``W_hat`` through ``ue``, is one ODE along a known path, and
    the sampled critic's error in ``dt`` is the only one left.
    """
    M = torch.tensor([[-0.2, 1.5], [-1.5, -0.2]])
    ident = ta.Identifier(LIN_A, LIN_B, Polynomial(2, 1), k=5e-3)
    critic = ta.Critic(Polynomial(2, degree=2, min_degree=2), LIN_B, np.eye(2), np.eye(1),
                       W0=[3.0, 0.0, 3.0])
    law = ta.ParameterEstimationError([critic.W_hat], gain=gamma2)
    tr = ta.simulate(lambda x, u: x @ M.T, ta.TrackingController(ident, critic), None, law,
                     [1.0, 0.5], T, dt, zero_reference(), excitation_watch=None,
                     record_every=round(T / dt))
    return tr.W_hat[-1, 0]


@pytest.mark.parametrize("gamma2", [10.0, 1000.0])
def test_critic_converges_at_second_order_in_dt(gamma2):
    """Halving dt cuts the change of W_hat(T) by 4 (by more than 3 at Gamma2 = 1000).

    Xi and Theta depend on W_hat through ue: a sample taken with the previous
    step's weights lags the law by a step, and the law held at the interval's
    end matrices is first order; either makes the critic first order in dt
    (ratio 2), with an error that grows with Gamma2. At Gamma2 = 1000,
    ``h Gamma2 lambda(P2)`` is near 1 at these steps, where a stiff solver's
    order is not yet its asymptotic one (3.3 here, 3.5 a halving later).
    """
    W = [critic_weights_along_a_given_trajectory(dt, gamma2=gamma2) for dt in (4e-3, 2e-3, 1e-3)]
    coarse, fine = (W[0] - W[1]).norm().item(), (W[1] - W[2]).norm().item()
    assert fine < 1e-4 if gamma2 < 100 else fine < 1e-5
    if gamma2 < 100:
        assert coarse / fine == pytest.approx(4.0, rel=0.05)
    else:
        assert 3.0 < coarse / fine < 4.4
