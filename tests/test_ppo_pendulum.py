"""Slow: PPO (mode ``none``) reaches the Pendulum-v1 goal within 300k steps (bench/pendulum.py)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "bench" / "pendulum.py"


@pytest.mark.slow
def test_ppo_solves_pendulum_within_300k_steps():
    spec = importlib.util.spec_from_file_location("bench_pendulum", BENCH)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    (result,) = module.main(["--steps", "300000", "--seed", "0", "--quiet"])
    assert result.final_return >= module.GOAL, result.curve
