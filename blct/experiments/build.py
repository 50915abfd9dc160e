"""A run's objects from its resolved config: seeding, the lower level and policy, the PPO
configuration, the training / validation / evaluation maps, and the PPO that holds a
checkpoint's policy for evaluation."""

from __future__ import annotations

import random
from typing import Any, cast

import numpy as np
import torch

from bilevel import BilevelPolicy, NLSLayer, QPLayer
from bilevel.nls.theseus_layer import Gradient as NLSGradient
from bilevel.qp.layer import Gradient as QPGradient
from bilevel.rl.config import PPOConfig
from bilevel.rl.ppo import PPO
from blct import scenarios
from blct.checkpoint import restore
from blct.config import SimParams, sim_params
from blct.experiments.run_config import PPO_TRAIN_FIELDS
from blct.lower.modes import lower_context, policy_mode
from blct.lower.qp import DQCTLowerLevel
from blct.sim.simulator import DQCTSim

__all__ = ["VALIDATION_SEED", "seed_everything", "build_lower", "build_policy", "ppo_config",
           "make_training_sim", "training_pool", "validation_set", "make_eval_sim",
           "evaluation_ppo"]

VALIDATION_SEED = 1_000_003  # training-pool seeds are the run seeds (small integers)


def seed_everything(seed: int) -> None:
    """Seed every generator a run draws from (torch, numpy, random), before anything
    random is built: the policy's initial weights come from torch's global generator."""
    random.seed(seed)
    np.random.seed(seed % 2**32)  # noqa: NPY002 - third-party code may draw from it
    torch.manual_seed(seed)


def build_lower(lower: dict[str, Any], params: SimParams, device: Any = "cpu") -> tuple[Any, Any]:
    """``(builder, layer)`` of the lower level a ``lower`` config asks for.

    ``lower=qp``: :class:`DQCTLowerLevel` + :class:`bilevel.QPLayer`; ``lower=nls``:
    :class:`~blct.lower.nls.DQCTNLSLowerLevel` + :class:`bilevel.NLSLayer` (theseus,
    an optional extra: a clear ImportError without it), its gradient ``lower.backward``
    in mode ``implicit``.
    """
    mode = policy_mode(lower)
    if lower["name"] == "nls":
        from blct.lower.nls import DQCTNLSLowerLevel

        # a config string: NLSLayer validates it
        backward = cast(NLSGradient, lower.get("backward", "implicit")
                        if mode == "implicit" else "detached")
        nls = NLSLayer(gradient=backward, **dict(lower.get("solver") or {}))
        return DQCTNLSLowerLevel(params, alpha=float(lower.get("alpha", 1.0)),
                                 device=device), nls
    gradient: QPGradient = "implicit" if mode == "implicit" else "detached"
    layer = QPLayer(lower.get("backend", "native"), gradient)
    return (None if mode == "none" else DQCTLowerLevel(params, device=device)), layer


def build_policy(cfg: dict[str, Any], sim: DQCTSim) -> BilevelPolicy:
    lower, train = cfg["lower"], cfg["train"]
    mode = policy_mode(lower)
    builder, layer = build_lower(lower, sim.params, sim.device)
    policy = BilevelPolicy(
        sim.obs_dim, sim.act_dim, builder, mode=mode,
        layer=layer,
        hidden=tuple(train["hidden"]), init_log_std=train["init_log_std"],
        action_scale=sim.action_scale.cpu(),
    )
    return policy.to(cfg.get("device", "cpu"))


def ppo_config(cfg: dict[str, Any]) -> PPOConfig:
    """Every :class:`PPOConfig` field ``train.*`` sets (the rest keep their defaults)."""
    t = cfg["train"]
    return PPOConfig(**{k: t[k] for k in PPO_TRAIN_FIELDS if k in t}, seed=int(cfg["seed"]),
                     projection_coef=float(cfg["lower"].get("projection_coef", 0.0)))


def make_training_sim(cfg: dict[str, Any]) -> DQCTSim:
    scen = cfg["scenario"]
    pool = scenarios.stack(training_pool(cfg, int(scen["pool_size"]), int(cfg["seed"])))
    return DQCTSim(pool, int(cfg["train"]["num_envs"]), sim_params(cfg), seed=int(cfg["seed"]),
                   device=cfg.get("device", "cpu"), context=lower_context(cfg["lower"]))



def training_pool(cfg: dict[str, Any], size: int, seed: int) -> list[scenarios.Layout]:
    """``size`` maps of the run's scenario from training stream ``seed``, with the run's
    share of hard-regime instances (``scenario.hard_fraction``)."""
    scen = cfg["scenario"]
    return scenarios.training_pool(scen["name"], size, seed=seed,
                                   hard_fraction=float(scen.get("hard_fraction", 0.0)))


def validation_set(cfg: dict[str, Any]) -> list[scenarios.Layout]:
    """Held-out maps for checkpoint selection: a training stream no pool ever uses, with
    the training pool's share of hard-regime instances."""
    return training_pool(cfg, int(cfg["train"]["val_instances"]), VALIDATION_SEED)



def make_eval_sim(cfg: dict[str, Any], n: int, context: str | None = None) -> DQCTSim:
    layouts = scenarios.test_set(cfg["scenario"]["name"])[:n]
    return DQCTSim(scenarios.stack(layouts), n, sim_params(cfg), fixed_assignment=True,
                   device=cfg.get("device", "cpu"),
                   context=context or lower_context(cfg["lower"]))


def evaluation_ppo(cfg: dict[str, Any], blob: dict[str, Any]) -> PPO:
    """A PPO shell holding a checkpoint's policy and normaliser, for evaluation."""
    saved = blob["config"]
    cfg = {**cfg, "lower": saved["lower"], "train": saved["train"]}
    sim = make_eval_sim(cfg, 1)
    ppo = PPO(build_policy(cfg, sim), sim, ppo_config(cfg))
    # the training simulator's state (its num_envs) has no meaning for evaluation
    restore(ppo, {**blob, "ppo": {**blob["ppo"], "env": None}}, cfg)
    return ppo
