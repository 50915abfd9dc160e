"""Resume keeps the record straight: the run's own config is used, a conflicting one is
refused (unless forced), and nothing in the run folder changes when resuming fails.

(That a killed and resumed run ends with the same bytes as an uninterrupted one is
``tests/test_reproducibility.py``.)"""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from blct.checkpoint import CheckpointError
from blct.experiments.job import compose, prepare, run_job, write_config
from blct.run_config import ConfigError, RunConfig, overridden_keys, resume_config

LEFT = ["+scenario=left", "train=smoke", "scenario.pool_size=4"]


@pytest.fixture()
def run_folder(tmp_path: Path) -> Path:
    """A run folder as a fresh run leaves it before its first checkpoint."""
    folder = tmp_path / "run"
    write_config(folder, compose([*LEFT, "seed=3"]))
    return folder


def resumed(folder: Path, *overrides: str) -> RunConfig:
    args = [f"resume={folder}", *overrides]
    return prepare(compose(args), args)[0]


def test_nothing_needs_repeating(run_folder: Path):
    cfg = resumed(run_folder)
    assert cfg.scenario.name == "left" and cfg.seed == 3
    assert cfg.train.num_envs == 8  # train=smoke, not the default preset
    assert cfg.resume == str(run_folder)


def test_budget_threads_and_eval_may_change(run_folder: Path):
    cfg = resumed(run_folder, "train.total_steps=4096", "threads=2", "eval.instances=5")
    assert cfg.train.total_steps == 4096
    assert cfg.threads == 2 and cfg.eval.instances == 5


@pytest.mark.parametrize("override,key", [
    ("+scenario=right", "scenario.name"),
    ("seed=4", "seed"),
    ("lower=none", "lower.name"),
    ("train.learning_rate=0.1", "train.learning_rate"),
    ("sim.tracking_tau=0.2", "sim.tracking_tau"),
])
def test_a_different_experiment_is_refused(run_folder: Path, override: str, key: str):
    before = (run_folder / "config.yaml").read_bytes()
    args = [f"resume={run_folder}", override]
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        run_job(compose(args), run_folder.parent / "unused", args)
    assert (run_folder / "config.yaml").read_bytes() == before
    assert not (run_folder / "metrics.csv").exists()


def test_resume_force_takes_the_new_values(run_folder: Path):
    cfg = resumed(run_folder, "seed=4", "resume_force=true")
    assert cfg.seed == 4


def test_repeating_the_same_values_is_fine(run_folder: Path):
    cfg = resumed(run_folder, "+scenario=left", "train=smoke", "seed=3")
    assert cfg.seed == 3


def test_a_corrupt_checkpoint_fails_before_the_config_is_touched(run_folder: Path):
    (run_folder / "checkpoints").mkdir()
    (run_folder / "checkpoints" / "last.pt").write_bytes(b"truncated")
    before = (run_folder / "config.yaml").read_bytes()
    args = [f"resume={run_folder}", "train.total_steps=2048"]
    with pytest.raises(CheckpointError, match="cannot read checkpoint"):
        run_job(compose(args), run_folder.parent / "unused", args)
    assert (run_folder / "config.yaml").read_bytes() == before


def test_resume_of_what_is_not_a_run_folder(tmp_path: Path):
    with pytest.raises(CheckpointError, match="no such run folder"):
        resumed(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(CheckpointError, match="not a run folder"):
        resumed(tmp_path / "empty")


def test_resume_to_evaluate_is_refused(run_folder: Path):
    with pytest.raises(ConfigError, match="mode=eval"):
        resumed(run_folder, "mode=eval")


def test_resume_config_rules():
    saved = {"a": 1, "train": {"total_steps": 10, "lr": 1.0}, "eval": {"n": 1}}
    asked = {"a": 2, "train": {"total_steps": 20, "lr": 1.0}, "eval": {"n": 3}, "new": 5}
    keys = overridden_keys(["train.total_steps=20", "+eval.n=3", "hydra.run.dir=x"])
    assert keys == ["train.total_steps", "eval.n"]
    out = resume_config(saved, asked, keys)
    # a: differs but not typed → the run's value; new key: today's default
    assert out == {"a": 1, "train": {"total_steps": 20, "lr": 1.0}, "eval": {"n": 3}, "new": 5}
    with pytest.raises(ConfigError, match="a: run has 1, asked 2"):
        resume_config(saved, asked, ["a"])
    assert resume_config(saved, asked, ["a"], force=True)["a"] == 2
    assert yaml.safe_load(yaml.safe_dump(out)) == out


def test_a_budget_below_the_steps_done_is_refused_before_writing(tmp_path: Path):
    """Issue 28, row 14: resuming with train.total_steps below the steps the run has done
    would re-evaluate and rewrite config.yaml to the smaller budget; it is refused."""
    args = [*LEFT, "train.total_steps=512", "eval.enabled=false"]
    folder = tmp_path / "run"
    run_job(compose(args), folder, args)
    before = {p.name: p.read_bytes() for p in folder.iterdir() if p.is_file()}
    again = [f"resume={folder}", "train.total_steps=256"]
    with pytest.raises(ConfigError, match=r"train\.total_steps=256 is below the 512 steps"):
        run_job(compose(again), tmp_path / "unused", again)
    assert {p.name: p.read_bytes() for p in folder.iterdir() if p.is_file()} == before
