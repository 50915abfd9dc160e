"""The paper's side of Table I: its methods, scenarios, metrics and published numbers,
and the trained checkpoints our comparison uses for the learned methods."""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence

from blct.worlds import EvalResult

__all__ = ["METHODS", "LABELS", "SCENARIO_ORDER", "SHORT", "METRICS", "PAPER_TABLE_I",
           "DEFAULT_CHECKPOINTS", "TRAIN_OVERRIDES", "MODE_OF", "Results"]

METHODS = ("astar", "rrtstar", "rl", "blct")
LABELS = {"astar": "A*", "rrtstar": "RRT*", "rl": "RL", "blct": "BLCT"}
#: The paper's column order (Left, Forward, Right).
SCENARIO_ORDER = ("left", "forward", "right")
SHORT = {"left": "L", "forward": "F", "right": "R"}
#: Table I metrics: key → (column title, unit or "%").
METRICS = {
    "success": ("success", "%"),
    "planning_s": ("planning s", "s"),
    "execution_s": ("execution s", "s"),
    "length_m": ("length m", "m"),
}


def _paper(success, planning, execution, length) -> dict[str, dict[str, float]]:
    cols = dict(zip(("success", "planning_s", "execution_s", "length_m"),
                    (success, planning, execution, length)))
    return {s: {k: v[i] for k, v in cols.items()} for i, s in enumerate(SCENARIO_ORDER)}


#: Table I of the paper (``paper/BLCT-paper.tex``), ``[method][scenario][metric]``.
PAPER_TABLE_I: dict[str, dict[str, dict[str, float]]] = {
    "astar": _paper((0.69, 0.63, 0.71), (0.3922, 0.2356, 0.4259), (7.3050, 5.2697, 7.7213),
                    (4.3736, 2.9359, 4.5467)),
    "rrtstar": _paper((0.58, 0.68, 0.61), (0.7002, 0.2513, 0.4319),
                      (11.5545, 8.6785, 10.6300), (6.4509, 4.8265, 6.5601)),
    "rl": _paper((0.34, 0.41, 0.40), (0.0962, 0.0782, 0.1033), (9.1226, 8.4317, 9.6377),
                 (4.9399, 5.9102, 6.3969)),
    "blct": _paper((0.74, 0.72, 0.76), (0.0388, 0.0624, 0.0610), (8.1080, 5.1783, 7.6481),
                   (4.7803, 3.3224, 4.9374)),
}

#: Trained checkpoints (relative to the repository root) used when none is given.
DEFAULT_CHECKPOINTS: dict[str, dict[str, str]] = {
    "blct": {s: f"runs/readme/{s}-detached/checkpoints/best.pt" for s in SCENARIO_ORDER},
    "rl": {s: f"runs/readme/{s}-none/checkpoints/best.pt" for s in SCENARIO_ORDER},
}
#: Hydra overrides that train a missing checkpoint of each learned method.
TRAIN_OVERRIDES = {"rl": ["lower=none"], "blct": ["lower=qp", "lower.gradient=detached"]}
MODE_OF = {"rl": "none", "blct": "detached"}

Results = Mapping[str, Mapping[str, EvalResult]]  # [method][scenario]


def _order(names: Iterable[str]) -> list[str]:
    """``names`` in the paper's column order, unknown ones after."""
    names = list(names)
    return [s for s in SCENARIO_ORDER if s in names] + [s for s in names
                                                        if s not in SCENARIO_ORDER]


def _methods(results: Results) -> list[str]:
    return [m for m in METHODS if m in results] + [m for m in results if m not in METHODS]


def _scenarios(results: Results, scenarios_: Sequence[str] | None) -> list[str]:
    if scenarios_ is not None:
        return _order(scenarios_)
    return _order({s for r in results.values() for s in r})

