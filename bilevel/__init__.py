"""Constrained bilevel learning: an upper level learned by policy gradient (PPO) or
off-policy (SAC) whose actions pass through a differentiable lower-level QP. Nothing here
knows about robots.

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
from bilevel.rl.sac import SAC
from bilevel.rl.sac_config import SACConfig
from bilevel.rl.sac_policy import BilevelActor

__all__ = [
    "QP", "QPLayer", "QPInfo", "LowerLevel", "BilevelPolicy", "PolicyStep", "Evaluation",
    "NLSProblem", "NLSLayer", "NLSInfo", "TheseusNotInstalled",
    "PPO", "PPOConfig", "SAC", "SACConfig", "BilevelActor", "BatchedEnv", "GymVectorAdapter",
    "BallLayer", "BallProblem",
    "SOLVED", "RELAXED", "FAILED", "STATUS_NAMES",
]
