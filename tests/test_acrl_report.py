"""acrl.report aggregates run folders into tables, curves and IQM intervals."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from acrl.report import iqm_ci, summarise

ROOT = Path(__file__).resolve().parent.parent


def test_iqm_interval_is_rliables_and_reproducible():
    pytest.importorskip("rliable")
    point, lo, hi = iqm_ci([1.0, 2.0, 3.0, 4.0, 100.0])
    assert point == pytest.approx(3.0)  # the middle three of five
    assert lo <= point <= hi
    assert iqm_ci([1.0, 2.0, 3.0, 4.0, 100.0]) == (point, lo, hi)


def test_summarise_two_tiny_runs(tmp_path: Path):
    pytest.importorskip("mujoco")
    pytest.importorskip("rliable")
    runs = tmp_path / "runs"
    seed0 = runs / "r_l2" / "detached" / "seed0"
    cmd = [sys.executable, str(ROOT / "examples" / "acrl.py"), "task=r_l2", "mode=detached",
           "seed=0", "total_steps=128", "num_envs=2", "train.num_steps=64",
           "train.num_minibatches=2", "train.update_epochs=1", "eval.every=128",
           "eval.episodes=1", "eval.bench_actions=10", "progress=false",
           f"hydra.run.dir={seed0}"]
    done = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    # the second seed's folder: the same run again (summarise reads folders, not seeds)
    shutil.copytree(seed0, seed0.parent / "seed1")
    out = tmp_path / "out"
    out.mkdir()
    summary = summarise(runs, out)
    s = summary["r_l2"]["detached"]
    assert s["seeds"] == 2 and s["steps"] == 128 and s["eval_violations_total"] == 0
    assert 0 <= s["projected_share"] <= 1 and s["cvxpy_us"] > 0
    assert (out / "r_l2_curves.png").exists() and "| r_l2 | detached |" in (
        out / "table.md").read_text()
    assert json.loads((out / "summary.json").read_text())["r_l2"]["detached"]["seeds"] == 2
    assert (out / "per_run" / "r_l2" / "detached" / "seed1" / "evals.csv").exists()
