"""Scenario registry, seeded training pools and the fixed test sets (two splits).

Seed streams (``k`` is the scenario's index in :data:`SCENARIOS`): instance ``i`` of the
*standard test* set of a scenario is drawn from ``np.random.SeedSequence([k, 1, i])``;
instance ``i`` of a *training* pool with seed ``s`` from ``np.random.SeedSequence([k, 0, s,
i])``; candidate ``a`` of instance ``i`` of the *hard test* split from
``np.random.SeedSequence([k, 2, i, a])`` with the generators' ``"hard"`` regime; the
hard-regime share of a training pool (``hard_fraction`` of :func:`training_params`, 0 by
default) from ``np.random.SeedSequence([k, 3, s, j])``. The spawn keys differ in their
second word, so no training pool ever replays a test instance's stream (standard or hard).

The standard test sets' parameters are also stored in ``blct/data/scenario_test_sets.json``
(written by :func:`write_test_set_json`), and a test checks that the code regenerates them
exactly. The hard split is drawn by rejection (instance ``i`` is its first candidate the
verifying A* solves), so its membership depends on planner runs: it is read from
``blct/data/scenario_hard_sets.json`` and ``blct/data/solvability_hard.json`` (written by
:mod:`blct.scenarios.hard`), and a test checks that the code regenerates the stored
parameters from the stored candidate indices.
"""

from __future__ import annotations

import json
from functools import lru_cache
from importlib import resources
from pathlib import Path
from types import ModuleType
from typing import Any, Protocol

import numpy as np

from blct.scenarios import forward, left, right
from blct.scenarios._common import REGIMES
from blct.scenarios.layout import Layout

__all__ = [
    "SCENARIOS",
    "TEST_SET_SIZE",
    "SPLITS",
    "REGIMES",
    "make_generator",
    "generate",
    "sample_params",
    "from_params",
    "grid_shape",
    "training_params",
    "training_pool",
    "hard_candidate_params",
    "test_set_params",
    "test_set",
    "write_test_set_json",
    "load_test_set_json",
    "load_hard_set_json",
    "load_hard_solvability_json",
    "TEST_SET_JSON",
    "HARD_SET_JSON",
    "HARD_SOLVABILITY_JSON",
]

SCENARIOS = ("left", "right", "forward")
TEST_SET_SIZE = 100
TEST_SET_JSON = "scenario_test_sets.json"
HARD_SET_JSON = "scenario_hard_sets.json"
HARD_SOLVABILITY_JSON = "solvability_hard.json"
#: Test splits: ``"standard"`` (the paper's distribution) and ``"hard"`` (near-limit
#: widths and forced switches to single file, see the generators' ``"hard"`` regime).
SPLITS = ("standard", "hard")

_MODULES: dict[str, ModuleType] = {"left": left, "right": right, "forward": forward}


class LayoutGenerator(Protocol):
    """``generate(rng) -> Layout``."""

    def __call__(self, rng: np.random.Generator) -> Layout: ...


def _module(name: str) -> ModuleType:
    if name not in _MODULES:
        raise ValueError(f"unknown scenario {name!r}; valid scenarios: {', '.join(SCENARIOS)}")
    return _MODULES[name]


def _split(split: str) -> str:
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; valid splits: {', '.join(SPLITS)}")
    return split


def make_generator(name: str) -> LayoutGenerator:
    """The generator ``generate(rng) -> Layout`` of scenario ``name`` (standard regime)."""
    return _module(name).generate


def generate(name: str, rng: np.random.Generator, regime: str = "standard") -> Layout:
    """One random layout of scenario ``name`` (``regime``: one of :data:`REGIMES`)."""
    return _module(name).generate(rng, regime)


def sample_params(
    name: str, rng: np.random.Generator, regime: str = "standard"
) -> dict[str, Any]:
    """The parameters of one random instance, without building its field (cheap)."""
    return _module(name).sample_params(rng, regime=regime)


def from_params(params: dict[str, Any], with_field: bool = True) -> Layout:
    """Rebuild a layout from its parameters (``params["scenario"]`` picks the scenario)."""
    return _module(params["scenario"]).build(params, with_field)


def grid_shape(name: str) -> tuple[int, int]:
    """``(H, W)`` of the geodesic grid shared by all instances of scenario ``name``."""
    return tuple(_module(name).GRID_SHAPE)


def _rng(name: str, *words: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([SCENARIOS.index(name), *words]))


def training_params(
    name: str, size: int, seed: int = 0, hard_fraction: float = 0.0
) -> list[dict[str, Any]]:
    """Parameters of the ``size`` instances of training pool ``seed`` (no fields built).

    ``hard_fraction`` of them (rounded) are drawn from the generators' ``"hard"`` regime
    (stream ``[k, 3, seed, j]``, never a hard-test stream) and come after the standard
    ones, so ``hard_fraction = 0`` is the standard pool as before, instance for instance.
    Hard-regime training instances are not verified by the planner: a few are unsolvable.
    ``size`` must be an integer ≥ 1 (a negative one gave an empty pool, which failed far
    from the cause).
    """
    _module(name)
    if isinstance(size, bool) or not isinstance(size, int | np.integer) or size < 1:
        raise ValueError(f"size must be an integer ≥ 1, got {size!r}")
    if seed < 0:
        raise ValueError("seed must be non-negative")
    if not 0.0 <= float(hard_fraction) <= 1.0:
        raise ValueError(f"hard_fraction must be in [0, 1], got {hard_fraction!r}")
    n_hard = int(round(float(hard_fraction) * size))
    std = [sample_params(name, _rng(name, 0, seed, i)) for i in range(size - n_hard)]
    hard = [sample_params(name, _rng(name, 3, seed, j), regime="hard") for j in range(n_hard)]
    return std + hard


def training_pool(
    name: str, size: int, seed: int = 0, hard_fraction: float = 0.0
) -> list[Layout]:
    """``size`` training layouts of scenario ``name`` from training stream ``seed``
    (``hard_fraction`` of them from the hard regime, see :func:`training_params`)."""
    return [from_params(p) for p in training_params(name, size, seed, hard_fraction)]


def hard_candidate_params(name: str, index: int, attempt: int) -> dict[str, Any]:
    """Parameters of candidate ``attempt`` of hard-split instance ``index`` (not verified)."""
    _module(name)
    if index < 0 or attempt < 0:
        raise ValueError("index and attempt must be non-negative")
    return sample_params(name, _rng(name, 2, index, attempt), regime="hard")


def test_set_params(name: str, split: str = "standard") -> list[dict[str, Any]]:
    """Parameters of the fixed test set of scenario ``name`` in ``split`` (fresh copies)."""
    _module(name)
    if _split(split) == "hard":
        return load_hard_set_json()["scenarios"][name]
    return [sample_params(name, _rng(name, 1, i)) for i in range(TEST_SET_SIZE)]


@lru_cache(maxsize=len(SCENARIOS) * len(SPLITS))
def _test_set(name: str, split: str) -> tuple[Layout, ...]:
    layouts = [from_params(p) for p in test_set_params(name, split)]
    if split == "hard":
        # every hard instance was kept because the verifying A* solved it; its tag
        # replaces the geometric pre-check, which is conservative at these widths
        tags = load_hard_solvability_json()
        for lay, ok, why in zip(
            layouts, tags["scenarios"][name], tags["reasons"][name], strict=True
        ):
            lay.solvable, lay.solvable_reason = bool(ok), why
    return tuple(layouts)


def test_set(name: str, split: str = "standard") -> list[Layout]:
    """The fixed 100-instance test set of scenario ``name`` (built once, then cached).

    ``split`` is ``"standard"`` (default) or ``"hard"`` (:data:`SPLITS`). Hard layouts
    carry the planner-verified solvability tag (all ``True``), standard ones the
    geometric pre-check. The layouts are shared by all callers: treat them as read-only.
    """
    _module(name)
    return list(_test_set(name, _split(split)))


def _data_json(filename: str) -> dict[str, Any]:
    text = resources.files("blct").joinpath("data").joinpath(filename).read_text()
    return json.loads(text)


def load_test_set_json() -> dict[str, list[dict[str, Any]]]:
    """The stored test-set parameters ``{scenario: [params, ...]}``."""
    return _data_json(TEST_SET_JSON)["scenarios"]


def load_hard_set_json() -> dict[str, Any]:
    """The stored hard split: ``{"scenarios": {name: [params]}, "attempts": {name: [a]},
    ...}`` (``attempts[i]`` is the accepted candidate of instance ``i``)."""
    return _data_json(HARD_SET_JSON)


def load_hard_solvability_json() -> dict[str, Any]:
    """The verifying A*'s record of the hard split (schema of ``solvability.json``, plus
    the rejected candidates)."""
    return _data_json(HARD_SOLVABILITY_JSON)


def write_test_set_json(path: str | Path) -> Path:
    """Write the test sets' parameters (not the fields) as JSON to ``path`` (the shipped
    copy is ``blct/data/scenario_test_sets.json`` of a source checkout; nothing writes
    into the installed package); returns the path."""
    path = Path(path)
    head = {
        "description": "Parameters of the fixed DQCT test sets; regenerate with "
        "blct.scenarios.registry.write_test_set_json(); rebuild a layout with "
        "blct.scenarios.from_params(params).",
        "seed_stream": "np.random.SeedSequence([scenario_index, 1, i])",
    }
    lines = ["{"] + [f" {json.dumps(k)}: {json.dumps(v)}," for k, v in head.items()]
    lines.append(' "scenarios": {')
    for k, name in enumerate(SCENARIOS):
        lines.append(f"  {json.dumps(name)}: [")
        rows = [f"   {json.dumps(p, separators=(',', ':'))}" for p in test_set_params(name)]
        lines.append(",\n".join(rows))
        lines.append("  ]" + ("," if k < len(SCENARIOS) - 1 else ""))
    lines += [" }", "}"]
    path.write_text("\n".join(lines) + "\n")
    return path


# not pytest tests when imported into a test module (pytest reads ``__test__``)
test_set.__dict__["__test__"] = False
test_set_params.__dict__["__test__"] = False
