"""Checkpoints that cannot be used give a clear :class:`CheckpointError`, not a traceback
from deep inside torch."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from blct.checkpoint import CHECKPOINT_VERSION, CheckpointError, load_checkpoint


def blob(**ppo) -> dict:
    state = {"policy": {"actor.0.weight": torch.ones(2, 2)}, "global_step": 8, "iteration": 1,
             "obs_rms": {"mean": torch.zeros(3), "var": torch.ones(3)}}
    state.update(ppo)
    return {"version": CHECKPOINT_VERSION, "config": {"lower": {"name": "qp"}, "train": {}},
            "ppo": state}


def save(tmp_path: Path, data) -> Path:
    path = tmp_path / "c.pt"
    torch.save(data, path)
    return path


def test_a_good_blob_loads(tmp_path: Path):
    assert load_checkpoint(save(tmp_path, blob()))["ppo"]["global_step"] == 8


def test_nan_weights_are_named(tmp_path: Path):
    bad = blob(policy={"actor.0.weight": torch.tensor([[1.0, float("nan")]])})
    with pytest.raises(CheckpointError, match=r"non-finite values in policy\.actor\.0\.weight"):
        load_checkpoint(save(tmp_path, bad))


def test_nan_normaliser_is_named(tmp_path: Path):
    bad = blob(obs_rms={"mean": torch.tensor([float("inf")]), "var": torch.ones(1)})
    with pytest.raises(CheckpointError, match=r"obs_rms\.mean"):
        load_checkpoint(save(tmp_path, bad))


def test_an_older_layout_is_named(tmp_path: Path):
    old = blob()
    del old["config"]["lower"]
    with pytest.raises(CheckpointError, match="lacks.*lower"):
        load_checkpoint(save(tmp_path, old))
    old = blob()
    del old["ppo"]["policy"]
    with pytest.raises(CheckpointError, match=r"ppo\.policy"):
        load_checkpoint(save(tmp_path, old))


def test_not_a_checkpoint(tmp_path: Path):
    with pytest.raises(CheckpointError, match="not a BLCT checkpoint"):
        load_checkpoint(save(tmp_path, {"weights": 1}))
    with pytest.raises(CheckpointError, match="not found"):
        load_checkpoint(tmp_path / "missing.pt")
    (tmp_path / "junk.pt").write_bytes(b"\x00" * 10)
    with pytest.raises(CheckpointError, match="cannot read"):
        load_checkpoint(tmp_path / "junk.pt")
