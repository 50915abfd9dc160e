"""Evaluation's safety margins at a lower cost, with the same values: the clearance of a
subset of environments (at given poses) equals the whole batch's, bit for bit, and
:func:`blct.experiments.evaluate.evaluate` (clearance of the active environments only, in
:class:`blct.sim.world.KinematicWorld`) reports what the whole-batch computation reports."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from blct import scenarios
from blct.config import SimParams
from blct.experiments import evaluate as ev
from blct.sim.simulator import DQCTSim
from blct.sim.world import KinematicWorld


def make_sim(n: int = 12, **params) -> DQCTSim:
    layouts = scenarios.test_set("left")[:n]
    return DQCTSim(scenarios.stack(layouts), n, SimParams(**params), fixed_assignment=True)


def test_subset_clearance_equals_the_whole_batch():
    sim = make_sim()
    sim.reset(seed=3)
    gen = torch.Generator().manual_seed(0)
    for _ in range(15):
        sim.step(torch.rand(sim.num_envs, sim.act_dim, generator=gen) * 2 - 1)
        full = sim.clearance()
        for envs in ([0], [3, 1, 7], list(range(sim.num_envs)), [11, 0]):
            idx = torch.tensor(envs)
            assert torch.equal(sim.clearance(idx), full[idx])
    # given poses: as if the batch stood there
    other = sim.state.clone()
    other[:, :2] += 0.05
    idx = torch.tensor([2, 5, 9])
    before = sim.state.clone()
    sub = sim.clearance(idx, other[idx])
    assert torch.equal(sim.state, before)  # the simulator's own state is not touched
    sim.state = other
    assert torch.equal(sub, sim.clearance()[idx])
    assert sim.clearance(torch.tensor([], dtype=torch.long)).shape == (0,)
    with pytest.raises(ValueError, match="envs must lie"):
        sim.clearance(torch.tensor([sim.num_envs]))


def whole_batch_clearance(self, reached, running):
    """The whole batch's computation: every environment at the poses reached, then the
    finished ones set to ``inf`` (nothing reads them)."""
    sim = self.sim
    now = sim.state
    sim.state = reached.to(now)
    clear = sim.clearance().cpu().numpy().astype(np.float64)
    sim.state = now
    clear[~running.numpy()] = np.inf
    return clear


@pytest.mark.parametrize("world", [{}, {"tracking_noise": 0.3}])
def test_evaluation_margins_equal_the_whole_batch_computation(monkeypatch, world):
    layouts = scenarios.test_set("left")[:10]
    gen = torch.Generator().manual_seed(1)

    def controller(obs, context):  # wanders, so episodes end at different steps
        return torch.rand(obs.shape[0], 5, generator=gen) * 2 - 1

    params = SimParams(time_limit=6.0, **world)
    gen.manual_seed(1)
    lean = ev.evaluate(controller, "left", params, instances=layouts)
    monkeypatch.setattr(KinematicWorld, "_clearance", whole_batch_clearance)
    gen.manual_seed(1)
    ref = ev.evaluate(controller, "left", params, instances=layouts)
    assert len(set(lean.decisions.tolist())) > 1  # some episodes ended before others
    for name in ("min_clearance", "near_wall", "success", "collision", "execution_time"):
        assert np.array_equal(getattr(lean, name), getattr(ref, name)), name
