"""Checkpoints that cannot be used give a clear :class:`CheckpointError`, not a traceback
from deep inside torch."""

from __future__ import annotations

import re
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


NAN = float("nan")


@pytest.mark.parametrize("where,state", [
    ("optimizer.state.0.exp_avg_sq", {"optimizer": {"state": {0: {
        "step": torch.tensor(3.0), "exp_avg": torch.zeros(2),
        "exp_avg_sq": torch.tensor([1.0, NAN])}}, "param_groups": [{"lr": 1e-3}]}}),
    ("optimizer.state.0.exp_avg", {"optimizer": {"state": {0: {
        "step": torch.tensor(3.0), "exp_avg": torch.tensor([float("inf"), 0.0]),
        "exp_avg_sq": torch.ones(2)}}, "param_groups": [{"lr": 1e-3}]}}),
    ("reward_scaler.rms.var", {"reward_scaler": {
        "rms": {"mean": torch.zeros(()), "var": torch.tensor(NAN), "count": torch.ones(())},
        "returns": torch.zeros(4)}}),
    ("reward_scaler.returns", {"reward_scaler": {
        "rms": {"mean": torch.zeros(()), "var": torch.ones(()), "count": torch.ones(())},
        "returns": torch.tensor([0.0, NAN])}}),
    ("next_obs", {"next_obs": torch.tensor([[NAN, 1.0]])}),
    ("env.state", {"env": {"state": torch.tensor([[0.0, float("-inf")]])}}),
])
def test_every_tensor_a_resume_uses_is_checked(tmp_path: Path, where: str, state: dict):
    """Issue 28 row 2: the check read only policy and obs_rms, so a NaN in the optimizer's
    second moment (or the return normaliser, or the environment state) passed it and the
    resumed run crashed in its first update."""
    with pytest.raises(CheckpointError, match=rf"non-finite values in {re.escape(where)}"):
        load_checkpoint(save(tmp_path, blob(**state)))


@pytest.mark.parametrize("where,state", [
    ("optimizer.state.0.exp_avg_sq", {"optimizer": {"state": {0: {
        "step": torch.tensor(3.0), "exp_avg": torch.zeros(2),
        "exp_avg_sq": torch.tensor([1.0, -2.0])}}, "param_groups": [{"lr": 1e-3}]}}),
    ("obs_rms.var", {"obs_rms": {"mean": torch.zeros(3), "var": torch.tensor([1.0, -1.0, 1.0])}}),
])
def test_a_negative_second_moment_is_named(tmp_path: Path, where: str, state: dict):
    """A negative variance (a square root of it is taken) is as unusable as a NaN one."""
    with pytest.raises(CheckpointError, match=rf"negative values in {re.escape(where)}"):
        load_checkpoint(save(tmp_path, blob(**state)))


def test_resume_from_a_nan_optimizer_state_writes_nothing(tmp_path: Path):
    """Issue 28 row 2 end to end: ``resume=<run>`` whose last checkpoint's Adam
    ``exp_avg_sq`` holds a NaN is refused naming the file and the tensor, before
    ``config.yaml`` (or anything else) in the run folder changes."""
    from blct.experiments.job import compose, run_job, write_config
    from tests.controller_cases import make_checkpoint

    left = ["+scenario=left", "train=smoke", "scenario.pool_size=4"]
    run = tmp_path / "run"
    write_config(run, compose(left))
    last = make_checkpoint(run / "checkpoints" / "last.pt", left[2:], hidden=(32, 32))
    saved = torch.load(last, weights_only=True)
    params = saved["ppo"]["optimizer"]["param_groups"][0]["params"]
    shapes = [t.shape for k, t in saved["ppo"]["policy"].items() if k != "action_scale"]
    assert len(shapes) == len(params)  # the policy's parameters, in the optimizer's order
    saved["ppo"]["optimizer"]["state"] = {i: {  # as after one Adam step, one NaN
        "step": torch.tensor(1.0), "exp_avg": torch.zeros(shape),
        "exp_avg_sq": torch.full(shape, NAN if i == params[-1] else 1.0)}
        for i, shape in zip(params, shapes, strict=True)}
    # the stand-in's 4 evaluation environments are not the run's 8: start them afresh
    saved["ppo"].update(env=None, next_obs=None, next_context=None)
    torch.save(saved, last)
    before = {p: p.read_bytes() for p in run.rglob("*") if p.is_file()}
    args = [f"resume={run}"]
    with pytest.raises(CheckpointError,
                       match=rf"{re.escape(str(last))}.*optimizer\.state\.{params[-1]}\.exp_avg_sq"):
        run_job(compose(args), tmp_path / "unused", args)
    assert {p: p.read_bytes() for p in run.rglob("*") if p.is_file()} == before
    assert not (tmp_path / "unused").exists()
