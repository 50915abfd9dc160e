"""Sweeps beyond one machine's processes: the same ``examples/dqct.py -m`` multirun through
the submitit launcher (``submitit_local``: Slurm's code path, jobs as local processes) and the
Ray launcher (a local Ray cluster). Each plugin is optional (the ``cluster``
extra, docs/sweeps.md): its test skips without it."""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
# jobs of one PPO iteration each, one validation map, no test-set evaluation
TINY = ["+scenario=left", "train=smoke", "train.total_steps=256", "train.val_instances=1",
        "eval.enabled=false", "sim.time_limit=10"]


def _installed(*modules: str) -> bool:
    try:
        return all(importlib.util.find_spec(m) is not None for m in modules)
    except ModuleNotFoundError:
        return False


def _sweep(tmp_path: Path, seeds: str, *launcher: str) -> list[str]:
    out = tmp_path / "multirun"
    cmd = [sys.executable, str(ROOT / "examples" / "dqct.py"), "-m", *TINY, f"seed={seeds}",
           *launcher, f"hydra.sweep.dir={out}"]
    res = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=900,
                         env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert res.returncode == 0, (res.stdout[-3000:], res.stderr[-3000:])
    return sorted(p.parent.name for p in out.glob("*/config.yaml"))


RUNS = ["left-qp-detached-seed0", "left-qp-detached-seed1"]


@pytest.mark.skipif(not _installed("hydra_plugins.hydra_submitit_launcher", "submitit"),
                    reason="the cluster extra (hydra-submitit-launcher) is not installed")
def test_submitit_local_sweep_runs_its_job_in_a_run_folder(tmp_path: Path):
    assert _sweep(tmp_path, "0", "hydra/launcher=submitit_local") == RUNS[:1]


@pytest.mark.slow  # two jobs, one after the other
@pytest.mark.skipif(not _installed("hydra_plugins.hydra_submitit_launcher", "submitit"),
                    reason="the cluster extra (hydra-submitit-launcher) is not installed")
def test_submitit_local_sweep_writes_one_run_folder_per_job(tmp_path: Path):
    assert _sweep(tmp_path, "0,1", "hydra/launcher=submitit_local") == RUNS


@pytest.mark.slow  # a Ray cluster starts first: 5.7 min here on a loaded machine (submitit: 3.6)
@pytest.mark.skipif(not _installed("hydra_plugins.hydra_ray_launcher", "ray"),
                    reason="the cluster extra's hydra-ray-launcher is not installed")
def test_ray_sweep_on_a_local_cluster_writes_one_run_folder_per_job(tmp_path: Path):
    launcher = ["hydra/launcher=ray", "+hydra.launcher.ray.init.num_cpus=2",
                "+hydra.launcher.ray.init.include_dashboard=false",
                "+hydra.launcher.ray.remote.num_cpus=1"]
    assert _sweep(tmp_path, "0,1", *launcher) == RUNS
