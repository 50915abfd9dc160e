"""Planner-verified solvability of the fixed test instances.

The geometric pre-check (:mod:`blct.scenarios.solvability`) is conservative; the tags
that :func:`verify_solvability` finds with :data:`VERIFY_CONFIG` (a finer and more
permissive A* than the baseline's) replace it wherever a stored file has the instance.
The shipped tags are package data (``blct/data/solvability.json``, read by
:func:`load_solvability`); :func:`write_solvability` writes only where it is told to.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import torch

from blct import scenarios
from blct.baselines import AStarConfig, AStarPlanner

__all__ = ["SOLVABILITY_JSON", "VERIFY_CONFIG", "DEFAULT_ASTAR", "load_solvability",
           "solvable_tags", "verify_solvability", "write_solvability"]

SOLVABILITY_JSON = "solvability.json"
#: The generous A* behind the planner-verified solvability tags: half the baseline's
#: lattice spacing, twice its heading steps (11.25°), 2 cm instead of 5 cm clearance, the
#: simulator's goal tolerance (less 1 cm) as goal radius, 5× the expansions, edges
#: re-checked every 2 cm of body motion. A failure is retried with the default A*.
VERIFY_CONFIG = AStarConfig(cell=0.05, headings=16, margin=0.02, goal_radius=0.19,
                            max_expansions=5_000_000, edge_repairs=100, shortcut=False,
                            check_step=0.02)
DEFAULT_ASTAR = AStarConfig()


def _print(message: str) -> None:
    print(message, flush=True)


def load_solvability(path: str | Path | None = None) -> dict[str, Any] | None:
    """The stored planner-verified tags (``None`` when there is no file)."""
    if path is None:
        res = resources.files("blct").joinpath("data").joinpath(SOLVABILITY_JSON)
        return json.loads(res.read_text()) if res.is_file() else None
    path = Path(path)
    return json.loads(path.read_text()) if path.is_file() else None


def solvable_tags(scenario: str, geometric: Sequence[bool],
                  data: Mapping[str, Any] | None) -> np.ndarray:
    """Tags of test instances ``0..len(geometric)-1``: the verified tag where ``data``
    has one (a bool), else the geometric tag."""
    stored = (data or {}).get("scenarios", {}).get(scenario, [])
    out = np.array([bool(g) for g in geometric])
    for i in range(min(len(stored), out.size)):
        if isinstance(stored[i], bool):
            out[i] = stored[i]
    return out


def verify_solvability(
    names: Sequence[str] = scenarios.SCENARIOS,
    config: AStarConfig = VERIFY_CONFIG,
    fallback: AStarConfig | None = DEFAULT_ASTAR,
    log: Callable[[str], None] | None = _print,
) -> dict[str, Any]:
    """Run the generous A* on every test instance (and ``fallback`` where it fails).

    Returns the JSON-ready ``{"planner", "config", "fallback_config", "scenarios":
    {name: [bool]}, "reasons": {name: [str]}, "planning_time_s": {name: [float]},
    "geometric": {name: [bool]}}``. A ``False`` tag means no A* found a path; it is
    evidence, not proof, that the instance is unsolvable.
    """
    torch.set_num_threads(1)
    planner = AStarPlanner(config)
    backup = AStarPlanner(fallback) if fallback is not None else None
    out: dict[str, Any] = {
        "description": "Planner-verified solvability of the fixed DQCT test instances "
        "(blct.experiments.solvability.verify_solvability): True where an A* found a "
        "collision-free path (exact box checks) from the start to the goal region.",
        "planner": "blct.baselines.AStarPlanner",
        "config": asdict(config),
        "fallback_config": asdict(fallback) if fallback is not None else None,
        "scenarios": {}, "reasons": {}, "planning_time_s": {}, "geometric": {},
    }
    for name in names:
        tags, reasons, times = [], [], []
        layouts = scenarios.test_set(name)
        for k, lay in enumerate(layouts):
            res = planner.plan(lay)
            reason = res.reason
            if not res.success and backup is not None:
                res2 = backup.plan(lay)
                reason = f"{res.reason}; fallback: {res2.reason}"
                res = res2 if res2.success else res
            tags.append(bool(res.success))
            reasons.append(reason)
            times.append(round(float(res.planning_time), 4))
            if log is not None and (not res.success or (k + 1) % 25 == 0):
                log(f"solvability {name}[{k}]: {res.success} ({reason})")
        out["scenarios"][name] = tags
        out["reasons"][name] = reasons
        out["planning_time_s"][name] = times
        out["geometric"][name] = [bool(lay.solvable) for lay in layouts]
    return out


def write_solvability(data: Mapping[str, Any], path: str | Path) -> Path:
    """Write :func:`verify_solvability`'s result to ``path``, merging with the scenarios
    already stored there. Nothing writes into the installed package: to ship new tags,
    copy the file over ``blct/data/solvability.json`` in a source checkout."""
    path = Path(path)
    old = load_solvability(path) or {}
    merged = {**old, **{k: v for k, v in data.items() if not isinstance(v, dict)}}
    for key, value in data.items():
        if isinstance(value, dict) and key not in ("config", "fallback_config"):
            merged[key] = {**old.get(key, {}), **value}
        elif isinstance(value, dict):
            merged[key] = value
    path.parent.mkdir(parents=True, exist_ok=True)
    text = json.dumps(merged, indent=1)
    path.write_text(text + "\n")
    return path

