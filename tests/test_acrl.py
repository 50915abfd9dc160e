"""The ACRL tasks (acrl/): exact lower levels (against the published per-action cvxpy
problem), violation counting on what is sent, and examples/acrl.py end to end."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from acrl.reference import compare
from acrl.tasks import VIOLATION_TOL, make_task
from bilevel import BallLayer, QPLayer

torch.set_num_threads(1)
ROOT = Path(__file__).resolve().parent.parent


def samples(task_name: str, n: int = 30, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    task = make_task(task_name)
    y = 2 * torch.randn(n, task.act_dim, generator=g)
    w = 8 * torch.randn(n, task.act_dim, generator=g, dtype=torch.float64)
    return task, y, (None if task_name == "r_l2" else w)


@pytest.mark.parametrize("name", ["hc_o", "h_m", "r_l2"])
def test_lower_level_is_the_published_projection(name: str):
    pytest.importorskip("cvxpy")
    task, y, w = samples(name)
    layer = BallLayer("detached") if task.layer_kind == "ball" else QPLayer("native", "detached")
    out = compare(task, layer, y, w, repeats=1)
    assert out["cvxpy_optimal"] == 30
    assert out["max_abs_diff_vs_cvxpy"] < 1e-4  # Clarabel's own tolerance
    z, info = layer(task.lower(y, w))
    assert bool((info.status == 0).all())
    assert float(task.violation(z.double(), w).max()) <= 1e-6  # r_l2 projects in float32
    assert float(task.violation(y.double(), w).max()) > VIOLATION_TOL  # some were outside


def test_auxiliary_formulation_agrees_with_the_facets():
    task, y, w = samples("hc_o", 40, seed=3)
    aux = make_task("hc_o", formulation="auxiliary")
    layer = QPLayer("native", "detached")
    z_f, _ = layer(task.lower(y, w))
    z_a, info = layer(aux.lower(y, w))
    assert z_a.shape == (40, 12) and aux.aux_dim == 6
    torch.testing.assert_close(z_a[:, :6], z_f, atol=2e-4, rtol=0)
    inside = task.violation(y.double(), w) <= 0
    torch.testing.assert_close(z_a[inside, :6], y[inside].double(), atol=1e-7, rtol=0)


def test_monitor_counts_violations_of_what_is_sent():
    pytest.importorskip("mujoco")
    from acrl.train import make_env

    task = make_task("h_m")
    env = make_env(task, 2, "none")  # mode none: the adapter clips to the box
    _, w = env.reset(seed=0)
    big = torch.tensor([[5.0, 5.0, 5.0], [0.0, 0.0, 0.0]])
    _, _, _, _, _, info = env.step(big)
    sent = big.clamp(-1, 1).double()
    expected = (task.violation(sent, w) > VIOLATION_TOL).double()
    assert info["action_clipped"].tolist() == [True, False]
    assert info["episode_metrics"]["clipped"].tolist() == [1.0, 0.0]
    assert info["episode_metrics"]["violations"].tolist() == expected.tolist()
    env.close()


@pytest.mark.parametrize("mode", [
    "implicit_penalty", pytest.param("none", marks=pytest.mark.slow)])  # a training each
def test_examples_acrl_runs_end_to_end(tmp_path: Path, mode: str):
    pytest.importorskip("mujoco")
    run_dir = tmp_path / "run"
    cmd = [sys.executable, str(ROOT / "examples" / "acrl.py"), "task=r_l2", f"mode={mode}",
           "total_steps=256", "num_envs=2", "train.num_steps=64", "train.num_minibatches=4",
           "train.update_epochs=1", "eval.every=128", "eval.episodes=2",
           "eval.bench_actions=20", "progress=false", f"hydra.run.dir={run_dir}"]
    done = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    for name in ("config.yaml", "metrics.csv", "timing.csv", "evals.csv", "eval.json",
                 "projection.json", "learning_curve.png", "checkpoints/last.pt"):
        assert (run_dir / name).exists(), name
    final = json.loads((run_dir / "eval.json").read_text())
    assert len(final["episodes"]) == 2 and final["steps"] == 256
    if mode != "none":
        assert final["violations"] == 0
        bench = json.loads((run_dir / "projection.json").read_text())
        assert bench["max_abs_diff_vs_cvxpy"] < 1e-4
    header = (run_dir / "metrics.csv").read_text().splitlines()[0]
    assert "us_per_call" not in header and "fps" not in header  # wall times: timing.csv


def test_bad_mode_exits_with_status_2(tmp_path: Path):
    done = subprocess.run([sys.executable, str(ROOT / "examples" / "acrl.py"), "mode=bogus",
                           f"hydra.run.dir={tmp_path / 'x'}"], cwd=tmp_path,
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and "unknown mode" in done.stderr
