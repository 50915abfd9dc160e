"""Checkpoints and rollout states for the controller tests (tests/test_controller.py,
tests/test_onnx_export.py): a policy with random weights, scaled so its commands reach
the limits and the walls (a fresh actor's output layer is initialised at gain 0.01), and
a random observation normaliser, saved as a real checkpoint; states from test-set
rollouts of the training-time path (``DQCTSim`` + ``PPO.predict``)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from blct import scenarios
from blct.checkpoint import load_checkpoint, save_checkpoint
from blct.experiments.build import build_policy, evaluation_ppo, make_eval_sim, ppo_config
from blct.experiments.job import compose
from blct.run_config import RunConfig
from blct.sim.simulator import DQCTSim

# Every world spelled out in full (the configuration's defaults may change)
IDEAL = ["locomotion=ideal", "sim.lower.predict_lag=false", "sim.lower.tube=0.0"]
GO1_PLAIN = ["locomotion=go1", "sim.lower.predict_lag=false", "sim.lower.tube=0.0"]
GO1_ROBUST = ["locomotion=go1", "sim.lower.predict_lag=true", "sim.lower.tube=1.0"]


def make_checkpoint(path: Path, overrides: list[str] = tuple(IDEAL), seed: int = 0,
                    gain: float = 60.0, hidden: tuple[int, ...] = (64, 64)) -> Path:
    """A checkpoint of an untrained policy (scaled output layer, random normaliser)."""
    from bilevel.rl.ppo import PPO

    cfg = RunConfig.from_dict(compose(["+scenario=left", "train=smoke",
                                       f"train.hidden=[{','.join(map(str, hidden))}]",
                                       *overrides]))
    torch.manual_seed(seed)
    sim = make_eval_sim(cfg, 4)
    ppo = PPO(build_policy(cfg, sim), sim, ppo_config(cfg))
    with torch.no_grad():
        last = [m for m in ppo.policy.actor if isinstance(m, torch.nn.Linear)][-1]
        last.weight.mul_(gain)
        last.bias.normal_(0.0, 0.3)
    if ppo.obs_rms is not None:
        obs, _ = sim.reset(seed=seed)
        g = torch.Generator().manual_seed(seed)
        ppo.obs_rms.mean = obs.double().mean(0) + 0.1 * torch.randn(sim.obs_dim, generator=g,
                                                                    dtype=torch.float64)
        ppo.obs_rms.var = obs.double().var(0) + 0.05 + 0.1 * torch.rand(
            sim.obs_dim, generator=g, dtype=torch.float64)
    save_checkpoint(path, ppo, cfg.to_dict(), {})
    return path


def training_path(path: Path, num: int = 8, steps: int = 40, seed: int = 0,
                  noise: float = 0.0) -> dict[str, Any]:
    """Roll the training-time path out on the first ``num`` test instances of the
    checkpoint's scenario (commands + ``noise`` · N(0, 1), so the states spread) and
    return the visited states with the command the training-time path gives at each
    (``DQCTSim.observe_at`` + ``PPO.predict`` in one batch) and its QP status."""
    blob = load_checkpoint(path)
    cfg = RunConfig.from_dict({**blob["config"], "device": "cpu"})
    ppo = evaluation_ppo(cfg, blob)
    params = cfg.sim
    layouts = scenarios.test_set(cfg.scenario.name)[:num]
    sim = DQCTSim(scenarios.stack(layouts), num, params, seed=seed, fixed_assignment=True)
    sim.reset(seed=seed)
    g = torch.Generator().manual_seed(seed)
    rec: dict[str, list] = {"state": [], "last_cmd": [], "velocity": [], "index": []}
    for _ in range(steps):
        rec["state"].append(sim.state.clone())
        rec["last_cmd"].append(sim.last_cmd.clone())
        rec["velocity"].append(sim.robot_velocity())
        rec["index"].append(sim.index.clone())
        obs, ctx = sim.observe_at(rec["state"][-1], rec["last_cmd"][-1], rec["index"][-1],
                                  rec["velocity"][-1])
        action = ppo.predict(obs, ctx)
        sim.step(action + noise * torch.randn(action.shape, generator=g))
    out = {k: torch.cat(v) for k, v in rec.items()}
    obs, ctx = sim_at(params, layouts).observe_at(out["state"], out["last_cmd"], out["index"],
                                                  out["velocity"])
    step = ppo.policy.act(ppo.normalize_obs(obs), ctx, deterministic=True)
    out["command"] = step.action.double().numpy()
    out["status"] = (step.info.status.numpy() if step.info is not None
                     else np.zeros(len(obs), np.int64))
    out["obs"] = ppo.normalize_obs(obs).numpy()
    out["layouts"] = layouts
    return {k: v.double().numpy() if isinstance(v, torch.Tensor) and v.is_floating_point()
            else v.numpy() if isinstance(v, torch.Tensor) else v for k, v in out.items()}


def sim_at(params, layouts) -> DQCTSim:
    sim = DQCTSim(scenarios.stack(layouts), len(layouts), params, fixed_assignment=True)
    sim.reset(seed=0)
    return sim
