"""Test problems with exact truths (as torchdiffeq's tests/problems.py)."""

import numpy as np
import scipy.linalg
import torch

import torchadp as ta
from models import na2014
from torchadp.bases import Polynomial

# A linear plant x' = A x + B u: the value of the LQR problem is e^T P e with
# P the Riccati solution, i.e. W = [P11, 2 P12, P22] in the basis [e1^2, e1 e2, e2^2].
LIN_A = [[0.0, 1.0], [-1.0, -1.0]]
LIN_B = [[0.0], [1.0]]


def riccati(A=LIN_A, B=LIN_B, Q=None, R=None):
    """The Riccati solution ``P`` and its weights in ``Polynomial(n, 2, min_degree=2)``."""
    Q = np.eye(len(A)) if Q is None else Q
    R = np.eye(np.array(B).shape[1]) if R is None else R
    P = scipy.linalg.solve_continuous_are(np.array(A), np.array(B), Q, R)
    n = P.shape[0]
    # the basis orders monomials lexicographically: x_i x_j, i <= j
    W = torch.tensor([P[i, j] * (1 if i == j else 2) for i in range(n) for j in range(i, n)])
    return torch.tensor(P), W


def linear_plant(A=LIN_A, B=LIN_B):
    At, Bt = torch.tensor(A), torch.tensor(B)
    return lambda x, u: x @ At.T + u @ Bt.T


def zero_reference(n=2):
    return lambda t: (torch.zeros(len(t), n), torch.zeros(len(t), n))


def paper_setup(batch_size=1, W0=(1.0, 1.0, 1.0), C0=None, gamma1=350.0, gamma2=0.2):
    ident = ta.Identifier(na2014.A, na2014.B, na2014.regressor(), k=1e-3, C0=C0,
                          batch_size=batch_size)
    critic = ta.Critic(na2014.critic_basis(), na2014.B, na2014.Q, na2014.R, W0=list(W0),
                       batch_size=batch_size)
    controller = ta.TrackingController(ident, critic)
    id_law = ta.ParameterEstimationError([ident.C_hat], gain=gamma1)
    critic_law = None if gamma2 is None else ta.ParameterEstimationError([critic.W_hat],
                                                                        gain=gamma2)
    return controller, id_law, critic_law


def linear_setup(batch_size=1, W0=(1.0, 0.0, 1.0), gamma2=5.0):
    ident = ta.Identifier(LIN_A, LIN_B, Polynomial(2, degree=1), k=1e-3, batch_size=batch_size)
    critic = ta.Critic(Polynomial(2, degree=2, min_degree=2), LIN_B, np.eye(2), np.eye(1),
                       W0=list(W0), batch_size=batch_size)
    controller = ta.TrackingController(ident, critic)
    return controller, ta.ParameterEstimationError([critic.W_hat], gain=gamma2)


C_TRUE = lambda: torch.tensor(na2014.C_TRUE)


def autograd_and_packaged_proposals(controller, runs, scale, cache, before=None):
    """``[(improvement, proposal)]`` of one search twice: by autograd (packages off), then
    packaged (in ``cache``); ``before(improvement)`` runs before the packaged one's search.

    The search: ``ModelPolicyImprovement(horizon=1, dt=0.1, count=8, iterations=4,
    compile=True)`` from the critic's ``W_hat`` at ``t = 0.5`` of the paper's reference.
    """
    from torchadp.improvement import ModelPolicyImprovement

    W = controller.critic.W_hat.detach().clone()
    found = []
    for where in (None, cache):
        ta.aot.set_cache_dir(where)
        improvement = ModelPolicyImprovement(horizon=1.0, dt=0.1, count=8, iterations=4,
                                             compile=True)
        if where is not None and before is not None:
            before(improvement)
        found.append((improvement, improvement.propose(controller, W.clone(), 0.5,
                                                       na2014.reference, scale, runs)))
    return found


def eager_packages(monkeypatch, run_sample=False):
    """``ta.aot.packaged`` replaced by the eager graph (or its ``sample``, ``run_sample``) in
    the package's place (packages are off in the tests); returns the set of the threads
    that ran one, filled as they run."""
    import threading

    ran = set()

    def packaged(graph, sample, args, sample_args, options, key=None, runners=1, path=None,
                 wait=True):
        def run(*inputs):
            ran.add(threading.get_ident())
            return (sample if run_sample else graph)(*inputs)
        return run, None

    monkeypatch.setattr(ta.aot, "packaged", packaged)
    return ran
