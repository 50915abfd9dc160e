"""Constrained bilevel learning: an upper level learned by policy gradient whose actions
pass through a differentiable lower-level QP. Nothing here knows about robots.

``NLSLayer`` (nonlinear least-squares lower levels) needs the optional theseus-ai extra;
importing :mod:`bilevel` does not.
"""

from bilevel.ball import BallLayer, BallProblem
from bilevel.info import FAILED, RELAXED, SOLVED, STATUS_NAMES, QPInfo
from bilevel.lower_level import LowerLevel
from bilevel.nls.problem import NLSInfo, NLSProblem
from bilevel.nls.theseus_extra import TheseusNotInstalled
from bilevel.nls.theseus_layer import NLSLayer
from bilevel.qp.layer import QPLayer
from bilevel.qp.problem import QP
from bilevel.rl.config import PPOConfig
from bilevel.rl.envs import BatchedEnv, GymVectorAdapter
from bilevel.rl.policy import BilevelPolicy, Evaluation, PolicyStep
from bilevel.rl.ppo import PPO

__all__ = [
    "QP", "QPLayer", "QPInfo", "LowerLevel", "BilevelPolicy", "PolicyStep", "Evaluation",
    "NLSProblem", "NLSLayer", "NLSInfo", "TheseusNotInstalled",
    "PPO", "PPOConfig", "BatchedEnv", "GymVectorAdapter", "BallLayer", "BallProblem",
    "SOLVED", "RELAXED", "FAILED", "STATUS_NAMES",
]
