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


def test_examples_acrl_trains_sac_through_the_projection(tmp_path: Path):
    """``algo=sac``: the off-policy upper level, the same run folder; the checkpoint holds
    the SAC state (replay buffer included) under ``sac`` and loads into a fresh build."""
    pytest.importorskip("mujoco")
    from acrl.train import build

    run_dir = tmp_path / "run"
    cmd = [sys.executable, str(ROOT / "examples" / "acrl.py"), "task=r_l2", "algo=sac",
           "mode=implicit", "total_steps=160", "num_envs=2", "sac.learning_starts=64",
           "sac.batch_size=32", "sac_hidden=[32,32]", "log_every=32", "eval.every=80",
           "eval.episodes=2", "eval.bench_actions=20", "progress=false",
           f"hydra.run.dir={run_dir}"]
    done = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    final = json.loads((run_dir / "eval.json").read_text())
    assert final["steps"] == 160 and final["violations"] == 0
    rows = (run_dir / "metrics.csv").read_text().splitlines()
    assert len(rows) == 1 + 5 and "loss/actor" in rows[0] and "fps" not in rows[0]
    blob = torch.load(run_dir / "checkpoints" / "last.pt", weights_only=True)
    _, sac, eval_env = build(blob["config"])
    sac.load_state_dict(blob["sac"])
    assert sac.global_step == 160 and len(sac.buffer) == 160
    sac.env.close()
    eval_env.close()


def test_sac_refuses_the_ppo_only_penalty_mode(tmp_path: Path):
    from acrl.bench import default_config
    from acrl.train import run

    cfg = default_config("r_l2", num_envs=1)
    cfg.update(algo="sac", mode="implicit_penalty")
    with pytest.raises(ValueError, match="no projection penalty"):
        run(cfg, tmp_path / "x")
    assert list(tmp_path.iterdir()) == []


def test_bad_mode_exits_with_status_2(tmp_path: Path):
    done = subprocess.run([sys.executable, str(ROOT / "examples" / "acrl.py"), "mode=bogus",
                           f"hydra.run.dir={tmp_path / 'x'}"], cwd=tmp_path,
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and "unknown mode" in done.stderr


@pytest.mark.parametrize("scale", [1e10, 1e20, 1e50, 1e100, 1e300])
def test_hc_o_at_huge_joint_velocities_is_solved_within_the_bound(scale: float):
    """Issue 28, row 6: at |w| ≳ 1e20 the projections came back SOLVED while the executed
    action exceeded Σ|wᵢaᵢ| ≤ 20 by 0.5–3.5 times the bound (the certificate's z-scale
    floor let the rounding noise of z through, ×|w| in the constraint's units)."""
    task = make_task("hc_o")
    g = torch.Generator().manual_seed(0)
    y = 2 * torch.randn(16, 6, generator=g, dtype=torch.float64)
    w = scale * torch.randn(16, 6, generator=g, dtype=torch.float64)
    z, info = QPLayer("native", "detached")(task.lower(y, w))
    assert bool((info.status == 0).all())
    assert float(task.violation(z, w).max()) <= 1e-9 * 20


@pytest.mark.parametrize("grad", [False, True])
def test_hc_o_with_a_wrong_width_w_names_the_expected_shape(grad: bool):
    """Issue 28: a w of the wrong width gave a bare broadcast error."""
    task = make_task("hc_o")
    y = torch.zeros(4, 6, requires_grad=grad)
    for w in (torch.ones(4, 5, dtype=torch.float64), torch.ones(3, 6, dtype=torch.float64)):
        with pytest.raises(ValueError, match=r"acrl lower level\.w has shape \(\d, \d\), "
                                             r"expected \(4, 6\) \(one w per action y\)"):
            task.lower(y, w)
    with pytest.raises(ValueError, match=r"acrl lower level\.y has shape \(4, 5\), "
                                         r"expected \(B, 6\)"):
        task.lower(torch.zeros(4, 5), torch.ones(4, 6, dtype=torch.float64))
    aux = make_task("hc_o", formulation="auxiliary")
    with pytest.raises(ValueError, match=r"acrl lower level\.w has shape \(4, 5\)"):
        aux.lower(y, torch.ones(4, 5, dtype=torch.float64))


BAD_SETTINGS = [
    ("total_steps", 0, "total_steps must be an integer ≥ 1, got 0"),
    ("total_steps", -100, "total_steps must be an integer ≥ 1, got -100"),
    ("total_steps", "abc", "total_steps must be an integer ≥ 1, got 'abc'"),
    ("eval.every", 0, "eval.every must be an integer ≥ 1, got 0"),
    ("num_envs", 0, "num_envs must be an integer ≥ 1, got 0"),
    ("eval.episodes", 0, "eval.episodes must be an integer ≥ 1, got 0"),
    ("eval.bench_actions", -1, "eval.bench_actions must be an integer ≥ 0, got -1"),
    ("threads", 0, "threads must be an integer ≥ 1, got 0"),
    ("seed", -1, "seed must be an integer ≥ 0, got -1"),
    ("seed", 1.5, "seed must be an integer ≥ 0, got 1.5"),
    ("hidden", [64, 0], "hidden must be a non-empty list of integers ≥ 1, got [64, 0]"),
    ("projection_coef", -1.0, "projection_coef must be a finite number ≥ 0, got -1.0"),
    ("mode", "bogus", "unknown mode 'bogus'"),
    ("train.num_steps", 0, "PPOConfig.num_steps must be a positive integer, got 0"),
    ("algo", "bogus", "unknown algo 'bogus'"),
    ("sac.batch_size", 0, "SACConfig.batch_size must be a positive integer, got 0"),
    ("sac_hidden", [], "sac_hidden must be a non-empty list of integers ≥ 1, got []"),
    ("log_every", 0, "log_every must be an integer ≥ 1, got 0"),
]


@pytest.mark.parametrize("key, value, message", BAD_SETTINGS)
def test_invalid_settings_are_refused_before_anything_is_written(tmp_path: Path, key: str,
                                                                 value, message: str):
    """Issue 28, row 8: total_steps=0 ran ('steps 0', rc 0), eval.every=0 raised
    ZeroDivisionError, num_envs=0 an IndexError, and refused runs left config.yaml. Each
    setting is now checked, naming the key and its valid range, before run() writes."""
    from acrl.bench import default_config
    from acrl.train import run

    cfg = default_config("hc_o", num_envs=4)
    *parents, last = key.split(".")
    node = cfg
    for part in parents:
        node = node[part]
    node[last] = value
    with pytest.raises(ValueError) as err:
        run(cfg, tmp_path / "x")
    assert message in str(err.value)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("override, message", [
    ("total_steps=0", "total_steps must be an integer ≥ 1, got 0"),
    ("eval.every=0", "eval.every must be an integer ≥ 1, got 0"),
    ("num_envs=0", "num_envs must be an integer ≥ 1, got 0")])
def test_invalid_numbers_exit_2_and_leave_no_folder(tmp_path: Path, override: str,
                                                    message: str):
    """The command line: exit 2 with the message, and the folder Hydra made is removed."""
    run_dir = tmp_path / "x"
    done = subprocess.run([sys.executable, str(ROOT / "examples" / "acrl.py"), override,
                           "progress=false", f"hydra.run.dir={run_dir}"], cwd=tmp_path,
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 2, (done.returncode, done.stderr[-2000:])
    assert f"error: {message}" in done.stderr and "Traceback" not in done.stderr
    assert list(tmp_path.iterdir()) == []
