"""The final evaluation of a training run (``eval.json``, ``timing.json``, ``episode.gif``)
and the strict JSON those files are written in."""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from bilevel.rl.ppo import PPO
from blct import scenarios
from blct.config import SimParams
from blct.experiments.build import make_eval_sim
from blct.experiments.evaluate import evaluate, policy_controller
from blct.lower.modes import lower_context, policy_gradient
from blct.run_config import RunConfig
from blct.worlds import EvalResult

__all__ = ["EVAL_TIMING_KEYS", "json_safe", "write_json", "run_evaluation",
           "world_of", "write_test_gif"]


#: Keys of :meth:`EvalResult.summary` that time the machine (``timing.json``, not
#: ``eval.json``, which is reproducible byte for byte).
EVAL_TIMING_KEYS = ("planning_time_per_decision_s", "planning_time_per_episode_s")


def json_safe(x: Any) -> Any:
    """``x`` as strict JSON holds it: mappings (keys as strings) and lists or tuples copied,
    numpy scalars as Python's, every NaN / inf float as ``None`` (JSON has no NaN; ``null``
    = no value). The one sanitizer of every JSON file the project writes."""
    if isinstance(x, Mapping):
        return {_json_key(k): json_safe(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [json_safe(v) for v in x]
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def _json_key(k: Any) -> str:
    return k if isinstance(k, str) else str(k.item() if isinstance(k, np.generic) else k)


def write_json(path: Path, data: Any) -> None:
    """Strict JSON (``allow_nan=False`` after :func:`json_safe`), written atomically."""
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(json_safe(data), indent=2, allow_nan=False) + "\n")
    tmp.replace(path)


def run_evaluation(ppo: PPO, cfg: RunConfig, run_dir: Path) -> dict[str, Any]:
    """Evaluate on the scenario's test set; write ``eval.json`` and ``timing.json``.

    The top-level figures are the run's own world (its ``sim`` config) on the standard
    split, named by its ``world`` and ``split`` keys (:func:`world_of`);
    ``eval.json["robustness"][split][world]`` repeats the evaluation under every
    locomotion preset of ``eval.worlds`` on every split of ``eval.splits``, over
    ``eval.noise_seeds`` seeds (:func:`blct.experiments.robustness.robustness_report`). Returns the
    summary (outcomes and timing together, as printed by the command)."""
    torch.set_num_threads(1)  # planning time is defined on one thread (docs/design.md §5)
    name = cfg.scenario.name
    k = cfg.eval.instances
    layouts = scenarios.test_set(name)[: int(k)] if k else None
    # the context the policy's lower level needs (a checkpoint's, in mode=eval)
    context = getattr(ppo.env, "context_kind", lower_context(cfg.lower))
    # What is measured is what is deployed: the onboard controller (blct.controller), where
    # it implements the run's lower level; the PPO policy otherwise (lower=nls, brake).
    from blct.controller import onboard_evaluation

    onboard = onboard_evaluation(ppo, cfg.sim, cfg.lower)
    make = onboard if onboard is not None else (lambda: policy_controller(ppo))
    result: EvalResult = evaluate(make(), name, cfg.sim,
                                  instances=layouts, device=cfg.device,
                                  context=context)
    everything = result.summary()
    summary: dict[str, Any] = {"scenario": name, "lower": policy_gradient(cfg.lower),
               "controller": "onboard" if onboard is not None else "policy",
               "world": world_of(cfg.sim), "split": "standard",
               # mode=eval: whether the checkpoint's own lower level and network were used
               # over what the command line asked (issue 28: never silently)
               **({"eval_use_checkpoint_config": cfg.eval_use_checkpoint_config}
                  if cfg.mode == "eval" else {}),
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
    worlds, splits = list(cfg.eval.worlds), list(cfg.eval.splits)
    if worlds and splits:
        from blct.experiments.robustness import robustness_report

        summary["robustness"] = robustness_report(
            make, name, cfg.sim, worlds, splits, seeds=range(cfg.eval.noise_seeds),
            instances=int(k) if k else None, context=context, device=cfg.device)
    write_json(run_dir / "eval.json", summary)
    write_json(run_dir / "timing.json", timing)
    if cfg.eval.gif:
        write_test_gif(ppo, cfg, run_dir / "episode.gif", context, onboard)
    torch.set_num_threads(cfg.threads)
    return {**summary, **{k: everything[k] for k in EVAL_TIMING_KEYS}}


def world_of(params: SimParams) -> str:
    """The name of the world ``params`` simulates: its locomotion preset
    (:data:`blct.model.locomotion.PRESETS`), or ``custom`` when it is none of them or the
    plain tracking model (``sim.tracking_*``) is on."""
    from blct.model.locomotion import PRESETS

    if not params.tracking:
        for name, preset in PRESETS.items():
            if params.locomotion == preset:
                return name
    return "custom"


def write_test_gif(ppo: PPO, cfg: RunConfig, path: Path, context: str | None = None,
                   onboard: Any = None) -> None:
    """Roll out the policy on test instance 0 and write the frames to a GIF: through the
    onboard controller ``onboard`` (a :class:`blct.controller.evaluation.OnboardEvaluation`) when
    given, as the evaluation does."""
    from blct.experiments.gifs import write_episode_gif

    controller = onboard() if onboard is not None else policy_controller(ppo)
    write_episode_gif(make_eval_sim(cfg, 1, context), controller, path, seed=0,
                      layouts=scenarios.test_set(cfg.scenario.name)[:1])
