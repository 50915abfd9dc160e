"""A run's objects from its resolved config: seeding, the lower level and policy, the PPO
configuration, the training / validation / evaluation maps, and the PPO that holds a
checkpoint's policy for evaluation."""

from __future__ import annotations

import random
from collections.abc import Mapping, Sequence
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
from blct.config import SimParams
from blct.lower.modes import lower_context, policy_gradient
from blct.lower.qp import DQCTLowerLevel
from blct.run_config import (
    LOWER_CONFIGS,
    ConfigError,
    LowerConfig,
    NLSLowerConfig,
    RunConfig,
    overridden_keys,
)
from blct.sim.simulator import DQCTSim

__all__ = ["VALIDATION_SEED", "seed_everything", "build_lower", "build_policy", "ppo_config",
           "make_training_sim", "training_pool", "validation_set", "make_eval_sim",
           "checkpoint_run_config", "evaluation_ppo"]

VALIDATION_SEED = 1_000_003  # training-pool seeds are the run seeds (small integers)


def seed_everything(seed: int) -> None:
    """Seed every generator a run draws from (torch, numpy, random), before anything
    random is built: the policy's initial weights come from torch's global generator."""
    random.seed(seed)
    np.random.seed(seed % 2**32)  # noqa: NPY002 - third-party code may draw from it
    torch.manual_seed(seed)


def build_lower(lower: LowerConfig | Mapping[str, Any], params: SimParams,
                device: Any = "cpu") -> tuple[Any, Any]:
    """``(builder, layer)`` of the lower level a ``lower`` config asks for.

    ``lower=qp``: :class:`DQCTLowerLevel` + :class:`bilevel.QPLayer`; ``lower=nls``:
    :class:`~blct.lower.nls.DQCTNLSLowerLevel` + :class:`bilevel.NLSLayer` (theseus,
    an optional extra: a clear ImportError without it), its gradient ``lower.backward``
    in mode ``implicit``.
    """
    if isinstance(lower, Mapping):  # a saved checkpoint's (or a bench's) plain dict
        lower = cast(LowerConfig, LOWER_CONFIGS[lower["name"]](**lower))
    mode = policy_gradient(lower)
    if isinstance(lower, NLSLowerConfig):
        from blct.lower.nls import DQCTNLSLowerLevel

        # a config string: NLSLayer validates it
        backward = cast(NLSGradient, lower.backward if mode == "implicit" else "detached")
        nls = NLSLayer(gradient=backward, **dict(lower.solver))
        return DQCTNLSLowerLevel(params, alpha=float(lower.alpha), device=device), nls
    gradient: QPGradient = "implicit" if mode == "implicit" else "detached"
    layer = QPLayer(cast(Any, lower.backend), gradient)  # a validated backend name
    return (None if mode == "none" else DQCTLowerLevel(params, device=device)), layer


def build_policy(cfg: RunConfig, sim: DQCTSim) -> BilevelPolicy:
    mode = policy_gradient(cfg.lower)
    builder, layer = build_lower(cfg.lower, sim.params, sim.device)
    policy = BilevelPolicy(
        sim.obs_dim, sim.act_dim, builder, gradient=mode,
        layer=layer,
        hidden=cfg.train.hidden, init_log_std=cfg.train.init_log_std,
        action_scale=sim.action_scale.cpu(),
    )
    return policy.to(cfg.device)


def ppo_config(cfg: RunConfig) -> PPOConfig:
    """The run's :class:`PPOConfig` (built by :meth:`RunConfig.from_dict`)."""
    return cfg.train.ppo


def make_training_sim(cfg: RunConfig) -> DQCTSim:
    pool = scenarios.stack(training_pool(cfg, cfg.scenario.pool_size, cfg.seed))
    return DQCTSim(pool, cfg.train.num_envs, cfg.sim, seed=cfg.seed, device=cfg.device,
                   context=lower_context(cfg.lower))


def training_pool(cfg: RunConfig, size: int, seed: int) -> list[scenarios.Layout]:
    """``size`` maps of the run's scenario from training stream ``seed``, with the run's
    share of hard-regime instances (``scenario.hard_fraction``)."""
    return scenarios.training_pool(cfg.scenario.name, size, seed=seed,
                                   hard_fraction=cfg.scenario.hard_fraction)


def validation_set(cfg: RunConfig) -> list[scenarios.Layout]:
    """Held-out maps for checkpoint selection: a training stream no pool ever uses, with
    the training pool's share of hard-regime instances."""
    return training_pool(cfg, cfg.train.val_instances, VALIDATION_SEED)


def make_eval_sim(cfg: RunConfig, n: int, context: str | None = None) -> DQCTSim:
    layouts = scenarios.test_set(cfg.scenario.name)[:n]
    return DQCTSim(scenarios.stack(layouts), n, cfg.sim, fixed_assignment=True,
                   device=cfg.device, context=context or lower_context(cfg.lower))


#: what evaluating a checkpoint compares between the command line and the checkpoint:
#: ``(config key, what it is read from)``; a key is compared only where the user typed it
#: (or the group holding it, ``lower=none``), so a plain ``mode=eval checkpoint=...``
#: evaluates the checkpoint as it was trained
EVAL_MATCH_KEYS = ("lower.name", "lower.gradient", "train.hidden")


def _match_value(cfg: RunConfig, key: str) -> Any:
    if key == "lower.name":
        return cfg.lower.name
    if key == "lower.gradient":
        return policy_gradient(cfg.lower)
    return list(cfg.train.hidden)


def checkpoint_run_config(cfg: RunConfig, saved: dict[str, Any],
                          overrides: Sequence[str] = ()) -> RunConfig:
    """The configuration ``mode=eval`` evaluates a checkpoint under: the request ``cfg``
    with the checkpoint's ``lower`` and ``train`` (its policy needs them).

    Raises :class:`ConfigError` naming both values where the command line (``overrides``)
    asked for another lower level, gradient mode or network than the checkpoint was
    trained with, unless ``eval_use_checkpoint_config=true``.
    """
    typed = overridden_keys(overrides)
    ckpt = RunConfig.from_dict({**cfg.to_dict(), "lower": saved["lower"],
                                "train": saved["train"]})
    if not cfg.eval_use_checkpoint_config:
        clashes = [f"{key}: checkpoint has {_match_value(ckpt, key)!r}, command line asks "
                   f"for {_match_value(cfg, key)!r}"
                   for key in EVAL_MATCH_KEYS
                   if any(key == k or key.startswith(k + ".") for k in typed)
                   and _match_value(ckpt, key) != _match_value(cfg, key)]
        if clashes:
            raise ConfigError(
                f"checkpoint={cfg.checkpoint} was trained otherwise than asked:\n  "
                + "\n  ".join(clashes)
                + "\ndrop those overrides (the checkpoint's are used) or add "
                "eval_use_checkpoint_config=true to evaluate it as it was trained")
    return ckpt


def evaluation_ppo(cfg: RunConfig, blob: dict[str, Any]) -> PPO:
    """A PPO shell holding a checkpoint's policy and normaliser, for evaluation (``cfg``
    has the checkpoint's lower level and network: :func:`checkpoint_run_config`)."""
    sim = make_eval_sim(cfg, 1)
    ppo = PPO(build_policy(cfg, sim), sim, ppo_config(cfg))
    # the training simulator's state (its num_envs) has no meaning for evaluation
    restore(ppo, {**blob, "ppo": {**blob["ppo"], "env": None}}, cfg)
    return ppo
