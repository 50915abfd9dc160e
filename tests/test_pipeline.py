"""End to end: examples/dqct.py trains, checkpoints, resumes, evaluates and renders.

A smoke configuration (a few PPO iterations, 10 s episodes, one noise seed) — it checks the
pipeline and its outputs, not a success threshold.
"""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parent.parent
SMOKE = ["train=smoke", "scenario.pool_size=4", "eval.instances=6", "threads=1",
         "sim.time_limit=10", "eval.noise_seeds=1"]


def dqct(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, str(ROOT / "examples" / "dqct.py"), *args],
        cwd=cwd, capture_output=True, text=True, timeout=600,
    )


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("smoke")
    out = tmp / "run"
    res = dqct("+scenario=left", *SMOKE, f"hydra.run.dir={out}", cwd=tmp)
    assert res.returncode == 0, res.stderr[-3000:]
    (tmp / "stdout.txt").write_text(res.stdout)
    return out


def test_the_run_folder_is_said_first_and_dqct_log_holds_the_log(run_dir: Path):
    stdout = (run_dir.parent / "stdout.txt").read_text().splitlines()
    assert stdout[0] == f"run folder: {run_dir}", stdout[:3]  # before training starts
    assert stdout[-1] == f"run folder: {run_dir}"
    log = (run_dir / "dqct.log").read_text()
    lines = log.splitlines()
    assert lines[0].endswith(f"[INFO] - run folder: {run_dir}"), lines[:2]
    assert "iteration 4, 1024 steps: training success" in log  # the last validation
    assert '"success_rate":' in log  # the evaluation summary
    for line in stdout:  # everything the console said is in the log
        assert line in log, line


def test_eval_json_names_the_world_and_split_of_every_block(run_dir: Path):
    summary = json.loads((run_dir / "eval.json").read_text())
    assert (summary["world"], summary["split"]) == ("go1", "standard")  # the training world
    assert set(summary["robustness"]) == {"standard", "hard"}
    for split, worlds in summary["robustness"].items():
        assert set(worlds) == {"ideal", "go1"}
        for world, report in worlds.items():
            assert (report["world"], report["split"]) == (world, split)


def test_world_of_names_the_preset_or_custom():
    import dataclasses

    from blct.config import SimParams
    from blct.experiments.run_eval import world_of
    from blct.model.locomotion import preset

    assert world_of(SimParams()) == "ideal"
    assert world_of(SimParams(locomotion=preset("go1_rough"))) == "go1_rough"
    assert world_of(SimParams(tracking_tau=0.2)) == "custom"
    custom = dataclasses.replace(preset("go1"), sway=0.3)
    assert world_of(SimParams(locomotion=custom)) == "custom"


def test_run_folder_is_complete(run_dir: Path):
    for name in ("config.yaml", "metrics.csv", "timing.csv", "eval.json", "timing.json",
                 "learning_curve.png", "episode.gif", "checkpoints/last.pt",
                 "checkpoints/best.pt"):
        assert (run_dir / name).is_file(), name
    assert any((run_dir / "tensorboard").iterdir())
    rows = list(csv.DictReader((run_dir / "metrics.csv").open()))
    assert len(rows) >= 2 and float(rows[-1]["steps"]) >= 1024
    summary = json.loads((run_dir / "eval.json").read_text())
    for key in ("success_rate", "collision_rate", "timeout_rate", "execution_time_s",
                "path_length_m"):
        assert key in summary
    timing = json.loads((run_dir / "timing.json").read_text())
    for key in ("planning_time_per_decision_s", "planning_time_per_episode_s"):
        assert key in timing
    assert len(timing["per_instance"]["planning_time_s"]) == 6
    assert summary["instances"] == 6
    assert 0.0 <= summary["success_rate"] <= 1.0
    blob = torch.load(run_dir / "checkpoints" / "last.pt", weights_only=True)
    assert blob["ppo"]["global_step"] >= 1024


def test_resume_continues_and_eval_mode(run_dir: Path, tmp_path: Path):
    before = len(list(csv.DictReader((run_dir / "metrics.csv").open())))
    res = dqct("+scenario=left", *SMOKE, f"resume={run_dir}", "train.total_steps=1536",
               "eval.enabled=false", f"hydra.run.dir={tmp_path / 'unused'}", cwd=tmp_path)
    assert res.returncode == 0, res.stderr[-3000:]
    rows = list(csv.DictReader((run_dir / "metrics.csv").open()))
    assert len(rows) > before
    assert float(rows[-1]["steps"]) >= 1536
    assert "resuming from checkpoints/last.pt at step 1024" in (run_dir / "dqct.log").read_text()
    blob = torch.load(run_dir / "checkpoints" / "last.pt", weights_only=True)
    assert blob["ppo"]["global_step"] >= 1536

    out = tmp_path / "eval"
    res = dqct("+scenario=left", *SMOKE, "mode=eval", "eval.gif=false",
               f"checkpoint={run_dir / 'checkpoints' / 'best.pt'}", f"hydra.run.dir={out}",
               cwd=tmp_path)
    assert res.returncode == 0, res.stderr[-3000:]
    assert json.loads((out / "eval.json").read_text())["instances"] == 6


def test_missing_or_unknown_scenario_fails_listing_choices(tmp_path: Path):
    res = dqct(f"hydra.run.dir={tmp_path / 'x'}", cwd=tmp_path)
    assert res.returncode != 0
    assert "left" in res.stderr and "forward" in res.stderr
    res = dqct("+scenario=diagonal", f"hydra.run.dir={tmp_path / 'y'}", cwd=tmp_path)
    assert res.returncode != 0
    assert "left" in res.stderr and "right" in res.stderr


def test_corrupt_checkpoint_is_a_clear_error(tmp_path: Path):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    res = dqct("+scenario=left", *SMOKE, "mode=eval", f"checkpoint={bad}",
               f"hydra.run.dir={tmp_path / 'z'}", cwd=tmp_path)
    assert res.returncode == 1
    assert "cannot read checkpoint" in res.stderr


def test_a_bad_config_value_fails_clearly(tmp_path: Path):
    """The command's side of validation (tests/test_run_config.py checks every value): exit
    status 2, the key named, no traceback, nothing written."""
    res = dqct("+scenario=left", *SMOKE, "lower.gradient=sideways",
               f"hydra.run.dir={tmp_path / 'w'}", cwd=tmp_path)
    assert res.returncode == 2, res.stderr[-2000:]
    assert "lower.gradient" in res.stderr and "Traceback" not in res.stderr
    assert not (tmp_path / "w").exists()


@pytest.mark.slow  # one subprocess per value; the default tier checks one
def test_bad_config_values_fail_clearly(tmp_path: Path):
    res = dqct("+scenario=left", *SMOKE, "sim.dt=-1", f"hydra.run.dir={tmp_path / 'v'}",
               cwd=tmp_path)
    assert res.returncode != 0
    assert "dt" in res.stderr
    for override, key in (("device=cuda", "device"), ("device=tpu", "device"),
                          ("train.total_steps=0", "train.total_steps"),
                          ("eval.instances=1000", "eval.instances")):
        if override == "device=cuda" and torch.cuda.is_available():
            continue
        res = dqct("+scenario=left", *SMOKE, override, f"hydra.run.dir={tmp_path / 'u'}",
                   cwd=tmp_path)
        assert res.returncode == 2, (override, res.stderr[-2000:])
        assert key in res.stderr and "Traceback" not in res.stderr, override
    assert not (tmp_path / "u" / "config.yaml").exists()


def test_table1_runs_learned_methods_in_the_ideal_world(run_dir: Path):
    """Table I compares every method in one world: a checkpoint trained under go1 (the
    default) is evaluated in the ideal world there, like the planners, not in its own
    training world (Table I under go1 is table1_worlds.md's)."""
    import numpy as np

    from blct import scenarios
    from blct.config import world_params
    from blct.experiments.evaluate import evaluate, policy_controller
    from blct.experiments.methods import run_policy
    from blct.model.locomotion import preset

    ckpt = run_dir / "checkpoints" / "best.pt"
    layouts = scenarios.test_set("left")[:3]
    result, ppo, params = run_policy("blct", "left", ckpt, layouts)
    assert params.locomotion == preset("ideal")
    again = evaluate(policy_controller(ppo), "left", params, instances=list(layouts))
    np.testing.assert_array_equal(result.execution_time, again.execution_time)
    _, _, go1 = run_policy("blct", "left", ckpt, layouts, world="go1")
    assert go1.locomotion == preset("go1")
    assert go1 == world_params(params, "go1")
