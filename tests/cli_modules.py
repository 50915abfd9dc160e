"""The example scripts as modules, for tests that call their ``main`` in process."""

from __future__ import annotations

import importlib.util
from pathlib import Path
from types import ModuleType

ROOT = Path(__file__).resolve().parents[1]


def compare_cli() -> ModuleType:
    """``examples/compare.py`` as a module (a fresh one per call)."""
    spec = importlib.util.spec_from_file_location("compare_cli", ROOT / "examples/compare.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod
