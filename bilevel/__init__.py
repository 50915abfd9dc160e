"""Constrained bilevel learning: an upper level learned by policy gradient whose actions
pass through a differentiable lower-level QP. Nothing here knows about robots."""

from .envs import BatchedEnv, GymVectorAdapter
from .info import FAILED, RELAXED, SOLVED, STATUS_NAMES, QPInfo
from .layer import QPLayer
from .policy import BilevelPolicy, Evaluation, PolicyStep
from .ppo import PPO, PPOConfig
from .qp import QP

__all__ = [
    "QP", "QPLayer", "QPInfo", "BilevelPolicy", "PolicyStep", "Evaluation",
    "PPO", "PPOConfig", "BatchedEnv", "GymVectorAdapter",
    "SOLVED", "RELAXED", "FAILED", "STATUS_NAMES",
]
