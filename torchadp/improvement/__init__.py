"""Policy improvement of the critic between samples: the contract and its implementations."""

from .base import PolicyImprovement
from .rollout import ModelPolicyImprovement, bfgs, closed_loop_cost, start_directions

__all__ = ["PolicyImprovement", "ModelPolicyImprovement", "bfgs", "closed_loop_cost",
           "start_directions"]
