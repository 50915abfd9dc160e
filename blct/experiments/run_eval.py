"""The final evaluation of a training run (``eval.json``, ``timing.json``, ``episode.gif``)
and the strict JSON those files are written in."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import torch

from bilevel.rl.ppo import PPO
from blct import scenarios
from blct.experiments.build import (
    build_policy,
    lower_context,
    make_eval_sim,
    policy_mode,
    ppo_config,
    sim_params,
)
from blct.experiments.checkpoint_files import restore
from blct.experiments.evaluate import EvalResult, evaluate, policy_controller

__all__ = ["evaluation_ppo", "EVAL_TIMING_KEYS", "json_safe", "write_json", "run_evaluation",
           "write_test_gif"]


def evaluation_ppo(cfg: dict[str, Any], blob: dict[str, Any]) -> PPO:
    """A PPO shell holding a checkpoint's policy and normaliser, for evaluation."""
    saved = blob["config"]
    cfg = {**cfg, "lower": saved["lower"], "train": saved["train"]}
    sim = make_eval_sim(cfg, 1)
    ppo = PPO(build_policy(cfg, sim), sim, ppo_config(cfg))
    # the training simulator's state (its num_envs) has no meaning for evaluation
    restore(ppo, {**blob, "ppo": {**blob["ppo"], "env": None}}, cfg)
    return ppo



#: Keys of :meth:`EvalResult.summary` that time the machine (``timing.json``, not
#: ``eval.json``, which is reproducible byte for byte).
EVAL_TIMING_KEYS = ("planning_time_per_decision_s", "planning_time_per_episode_s")


def json_safe(x: Any) -> Any:
    """``x`` with every NaN / inf float as ``None`` (JSON has no NaN; ``null`` = no value)."""
    if isinstance(x, dict):
        return {k: json_safe(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [json_safe(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def write_json(path: Path, data: Any) -> None:
    """Strict JSON (``allow_nan=False`` after :func:`json_safe`), written atomically."""
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(json_safe(data), indent=2, allow_nan=False) + "\n")
    tmp.replace(path)


def run_evaluation(ppo: PPO, cfg: dict[str, Any], run_dir: Path) -> dict[str, Any]:
    """Evaluate on the scenario's test set; write ``eval.json`` and ``timing.json``.

    The top-level figures are the run's own world (its ``sim`` config) on the standard
    split; ``eval.json["robustness"][split][world]`` repeats the evaluation under every
    locomotion preset of ``eval.worlds`` on every split of ``eval.splits``, over
    ``eval.noise_seeds`` seeds (:func:`blct.experiments.robustness.robustness_report`). Returns the
    summary (outcomes and timing together, as printed by the command)."""
    torch.set_num_threads(1)  # planning time is defined on one thread (docs/design.md §5)
    name = cfg["scenario"]["name"]
    k = (cfg.get("eval") or {}).get("instances")
    layouts = scenarios.test_set(name)[: int(k)] if k else None
    # the context the policy's lower level needs (a checkpoint's, in mode=eval)
    context = getattr(ppo.env, "context_kind", lower_context(cfg["lower"]))
    # What is measured is what is deployed: the onboard controller (blct.controller.onboard), where
    # it implements the run's lower level; the PPO policy otherwise (lower=nls, brake).
    from blct.controller import onboard_evaluation

    onboard = onboard_evaluation(ppo, cfg)
    make = onboard if onboard is not None else (lambda: policy_controller(ppo))
    result: EvalResult = evaluate(make(), name, sim_params(cfg),
                                  instances=layouts, device=cfg.get("device", "cpu"),
                                  context=context)
    everything = result.summary()
    summary = {"scenario": cfg["scenario"]["name"], "lower": policy_mode(cfg["lower"]),
               "controller": "onboard" if onboard is not None else "policy",
               **{k: v for k, v in everything.items() if k not in EVAL_TIMING_KEYS}}
    summary["per_instance"] = {
        "success": result.success.tolist(),
        "collision": result.collision.tolist(),
        "execution_time_s": result.execution_time.tolist(),
        "path_length_m": result.path_length.tolist(),
        "solvable": result.solvable.tolist(),
    }
    timing = {"scenario": summary["scenario"], "threads": 1,
              **{k: everything[k] for k in EVAL_TIMING_KEYS},
              "per_instance": {"planning_time_s": result.planning_time.tolist(),
                               "decisions": result.decisions.tolist()}}
    ev = cfg.get("eval") or {}
    worlds, splits = list(ev.get("worlds") or []), list(ev.get("splits") or [])
    if worlds and splits:
        from blct.experiments.robustness import robustness_report

        summary["robustness"] = robustness_report(
            make, name, sim_params(cfg), worlds, splits,
            seeds=range(int(ev.get("noise_seeds", 3))),
            instances=int(k) if k else None, context=context, device=cfg.get("device", "cpu"))
    write_json(run_dir / "eval.json", summary)
    write_json(run_dir / "timing.json", timing)
    if cfg.get("eval", {}).get("gif", True):
        write_test_gif(ppo, cfg, run_dir / "episode.gif", context, onboard)
    torch.set_num_threads(int(cfg.get("threads", 1)))
    return {**summary, **{k: everything[k] for k in EVAL_TIMING_KEYS}}


def write_test_gif(ppo: PPO, cfg: dict[str, Any], path: Path, context: str | None = None,
                   onboard: Any = None) -> None:
    """Roll out the policy on test instance 0 and write the frames to a GIF: through the
    onboard controller ``onboard`` (a :class:`blct.controller.onboard.OnboardEvaluation`) when
    given, as the evaluation does."""
    from blct.experiments.gifs import write_episode_gif

    controller = onboard() if onboard is not None else policy_controller(ppo)
    write_episode_gif(make_eval_sim(cfg, 1, context), controller, path, seed=0,
                      layouts=scenarios.test_set(cfg["scenario"]["name"])[:1])
