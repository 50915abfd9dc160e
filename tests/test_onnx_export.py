"""The exported actor (blct.controller.onnx_export.export_onnx): ONNX Runtime's mean equals
torch's, and the controller on it gives the training-time commands. Skips without the deploy extra;
without it the export names the install command."""

from __future__ import annotations

import builtins
from pathlib import Path

import numpy as np
import pytest
import torch

from blct.controller.actor import read_checkpoint
from blct.controller.controller import CERTIFIED, Controller
from blct.controller.onnx_export import export_onnx, onnx_session
from blct.run_config import RunConfig
from tests.controller_cases import GO1_ROBUST, make_checkpoint, training_path


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory) -> Path:
    return make_checkpoint(tmp_path_factory.mktemp("onnx") / "best.pt", GO1_ROBUST, seed=7,
                           hidden=(48, 32))


def test_onnx_actor_equals_torch(ckpt, tmp_path):
    pytest.importorskip("onnxruntime")
    onnx = pytest.importorskip("onnx")
    from blct.checkpoint import load_checkpoint
    from blct.experiments.build import evaluation_ppo

    blob = load_checkpoint(ckpt)
    ppo = evaluation_ppo(RunConfig.from_dict({**blob["config"], "device": "cpu"}), blob)
    path = tmp_path / "actor.onnx"
    data = export_onnx(ckpt, path)
    assert path.read_bytes() == data
    onnx.checker.check_model(onnx.load(str(path)))
    sess = onnx_session(path)
    g = torch.Generator().manual_seed(0)
    for batch in (1, 7, 256):
        obs = 3 * torch.randn(batch, ppo.policy.obs_dim, generator=g)
        want = ppo.policy.upper(obs).detach().numpy()
        got = sess.run(None, {"obs": obs.numpy()})[0]
        assert got.shape == (batch, 5) and got.dtype == np.float32
        np.testing.assert_allclose(got, want, rtol=0, atol=2e-6)
    # and it is the checkpoint's actor, not some other network
    other = export_onnx(read_checkpoint(make_checkpoint(tmp_path / "o.pt", GO1_ROBUST, seed=8,
                                                        hidden=(48, 32)))[1])
    got = onnx_session(other).run(None, {"obs": obs.numpy()})[0]
    assert np.abs(got - want).max() > 1e-2


def test_controller_on_onnx_gives_the_training_commands(ckpt):
    pytest.importorskip("onnxruntime")
    r = training_path(ckpt, num=6, steps=25, noise=0.3, seed=3)
    ctl = Controller.load(ckpt, backend="onnx")
    ctl.set_maps(r["layouts"])
    z = ctl.batch(r["state"], r["velocity"], r["last_cmd"], r["index"])
    ok = ctl.status == CERTIFIED
    np.testing.assert_array_equal(ok, r["status"] == 0)
    assert ok.mean() > 0.9 and np.abs(z[ok] - r["command"][ok]).max() <= 1e-6
    lean = Controller.load(ckpt)
    lean.set_maps(r["layouts"])
    np.testing.assert_allclose(lean.batch(r["state"], r["velocity"], r["last_cmd"],
                                          r["index"])[ok], z[ok], atol=1e-6)


def test_without_onnx_the_error_names_the_install(ckpt, monkeypatch):
    real = builtins.__import__

    def no_onnx(name, *args, **kwargs):
        if name.split(".")[0] in ("onnx", "onnxruntime"):
            raise ImportError(f"No module named {name!r}")
        return real(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_onnx)
    with pytest.raises(ImportError, match=r"pip install -e \"\.\[deploy\]\""):
        export_onnx(ckpt)
    with pytest.raises(ImportError, match="deploy extra"):
        Controller.load(ckpt, backend="onnx")
