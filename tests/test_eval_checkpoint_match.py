"""``mode=eval`` evaluates the policy a checkpoint holds with the lower level and network it
was trained with: a command line that asks for another lower level, gradient mode or
network size is refused (naming both) unless ``eval_use_checkpoint_config=true`` says to
use the checkpoint's, which ``eval.json`` records (issue 28, row 1)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml

from blct.experiments.job import compose, run_job
from blct.run_config import ConfigError

LEFT = ["+scenario=left", "train=smoke", "scenario.pool_size=2"]
EVAL = ["mode=eval", "eval.gif=false", "eval.instances=1", "eval.worlds=[]"]


@pytest.fixture(scope="module")
def qp_checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A ``lower=qp`` detached checkpoint with train=smoke's network (a smoke run)."""
    args = [*LEFT, "train.total_steps=256", "eval.enabled=false"]
    folder = tmp_path_factory.mktemp("run")
    run_job(compose(args), folder, args)
    return folder / "checkpoints" / "best.pt"


def evaluate(tmp_path: Path, ckpt: Path, *overrides: str) -> Path:
    args = ["+scenario=left", *EVAL, f"checkpoint={ckpt}", *overrides]
    run_job(compose(args), tmp_path / "eval", args)
    return tmp_path / "eval"


@pytest.mark.parametrize("override,named", [
    ("lower=none", r"lower\.name: checkpoint has 'qp', command line asks for 'none'"),
    ("lower.gradient=implicit",
     r"lower\.gradient: checkpoint has 'detached', command line asks for 'implicit'"),
    ("train.hidden=[16]", r"train\.hidden: checkpoint has \[32, 32\], command line asks "
                          r"for \[16\]"),
])
def test_a_mismatch_is_refused_naming_both(tmp_path: Path, qp_checkpoint: Path,
                                           override: str, named: str):
    with pytest.raises(ConfigError, match=named):
        evaluate(tmp_path, qp_checkpoint, override)
    assert not (tmp_path / "eval").exists()  # nothing written


def test_the_plain_command_evaluates_the_checkpoints_lower_level(tmp_path: Path,
                                                                  qp_checkpoint: Path):
    folder = evaluate(tmp_path, qp_checkpoint)
    report = json.loads((folder / "eval.json").read_text())
    assert report["lower"] == "detached" and report["eval_use_checkpoint_config"] is False


def test_the_flag_uses_the_checkpoints_config_and_says_so(tmp_path: Path,
                                                          qp_checkpoint: Path):
    folder = evaluate(tmp_path, qp_checkpoint, "lower=none", "eval_use_checkpoint_config=true")
    report = json.loads((folder / "eval.json").read_text())
    assert report["lower"] == "detached" and report["eval_use_checkpoint_config"] is True
    saved = yaml.safe_load((folder / "config.yaml").read_text())
    assert saved["lower"]["name"] == "qp"  # config.yaml says what was evaluated
