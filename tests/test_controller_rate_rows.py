"""The onboard controller with the command-rate rows (``sim.lower.rate_rows``, go1_walking):
its commands equal the training-time path's (DQCTSim.observe_at + PPO.predict), so its
compiled rate rows (blct.lower.robust_kernels) are the simulator's; and they bind."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from blct.controller.controller import CERTIFIED, Controller
from blct.controller.kernels import _I_RATE
from blct.lower.rows import N_VELOCITY_ROWS as V
from tests.controller_cases import make_checkpoint, sim_at, training_path

TOL = 1e-6
RATE = ["locomotion=go1_walking", "sim.lower.predict_lag=true", "sim.lower.tube=1.0",
        "sim.lower.rate_rows=true", "sim.lower.walls_per_body=6"]


@pytest.fixture(scope="module")
def case(tmp_path_factory):
    path = make_checkpoint(tmp_path_factory.mktemp("ckpt") / "best.pt", RATE, seed=5)
    return path, training_path(path, noise=0.3, seed=6)


def test_commands_with_rate_rows_equal_the_training_path(case):
    path, r = case
    ctl = Controller.load(path)
    assert ctl.params.lower.rate_rows and ctl.ip[_I_RATE] == 1
    ctl.set_maps(r["layouts"])
    z = ctl.batch(r["state"], r["velocity"], r["last_cmd"], r["index"])
    certified = ctl.status == CERTIFIED
    assert certified.mean() > 0.9
    np.testing.assert_array_equal(certified, r["status"] == 0)
    assert np.abs(z[certified] - r["command"][certified]).max() <= TOL
    np.testing.assert_array_equal(z[~certified], 0.0)
    # its rows are the simulator's: the velocity rows with the rate rows to the bit (one
    # kernel, blct.lower.robust_kernels.rate_rows_env), all rows to float32 rounding
    sim = sim_at(ctl.params, r["layouts"])
    _, ctx = sim.observe_at(*(torch.from_numpy(r[k]).float()
                              for k in ("state", "last_cmd")),
                            torch.from_numpy(r["index"]),
                            torch.from_numpy(r["velocity"]).float())
    G, h = ctl._buffers[len(z)][1:3]
    np.testing.assert_array_equal(h[:, :V], ctx["h"][:, :V].numpy())
    np.testing.assert_allclose(h, ctx["h"].numpy(), rtol=0, atol=1e-5)
    np.testing.assert_allclose(G, ctx["G"].numpy(), rtol=0, atol=1e-5)
    t = ctl.params.team
    box = np.array([t.vx_max, t.vx_max, t.vy_max, t.vy_max] * 2 + [t.omega_max] * 4)
    assert (h[:, :12] < box - 1e-3).any()  # the rate rows tighten the box
    # without its rate rows (same weights, same α) the commands differ: the rows bind
    ctl.ip[_I_RATE] = 0
    z_free = ctl.batch(r["state"], r["velocity"], r["last_cmd"], r["index"])
    both = certified & (ctl.status == CERTIFIED)
    assert np.abs(z_free[both] - z[both]).max() > 1e-2
