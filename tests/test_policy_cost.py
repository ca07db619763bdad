"""The truth for the paper's critic: the cost J(W) of its policy on plant (42), and W_best."""

import math

import torch

from experiments import na2014 as experiment
from experiments.na2014_best import hjb_residual
from models import na2014


def test_w_best_is_a_stationary_point_below_the_papers_weights():
    W = torch.tensor(na2014.W_BEST, requires_grad=True)
    J, admissible = na2014.policy_cost(W)
    (grad,) = torch.autograd.grad(J, W)
    assert admissible and grad.norm() < 1e-6
    J = J.detach()
    assert abs(float(J) - na2014.J_BEST) < 1e-6
    assert grad[0] == 0  # W1 does not act on the control
    J_paper, _ = na2014.policy_cost(torch.tensor(na2014.W_STAR))
    assert float(J) <= float(J_paper) and abs(float(J_paper) - na2014.J_PAPER) < 1e-6


def test_policy_cost_of_a_destabilising_feedback_is_not_admissible():
    J, admissible = na2014.policy_cost(torch.tensor([[1.0, 1.0, 1.0], [0.5, 0.0, -1.0]]))
    assert admissible.tolist() == [True, False]
    assert abs(float(J[0]) - na2014.J_W0) < 1e-6 and math.isinf(float(J[1]))


def test_hjb_residual_of_the_papers_weights_is_not_zero():
    """W* = [0.5, 0, 1] is optimal for the V-L plant, not for (42)."""
    assert hjb_residual(na2014.W_STAR) > 0.1


def test_summary_reports_the_critic_regret_per_run():
    cost = experiment.critic_cost(torch.tensor([na2014.W_BEST, [1.0, 1.0, 1.0],
                                                 [float("nan")] * 3]))
    assert abs(cost["critic_regret"][0]) < 1e-6
    assert abs(cost["critic_regret"][1] - (na2014.J_W0 / na2014.J_BEST - 1)) < 1e-6
    assert cost["critic_regret"][2] is None and cost["critic_admissible"] == [True, True, False]
