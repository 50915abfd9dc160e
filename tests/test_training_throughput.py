"""The lean training path: PPO's Adam is torch's, bit for bit, without importing
``torch._dynamo``; a detached update reads no lower-level context. No timing here (the
figures are in docs/performance.md); these are the properties that keep the learning unchanged."""

from __future__ import annotations

import copy
import math
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from test_ppo import make_ppo
from torch import nn

from bilevel.rl.adam import Adam

torch.set_num_threads(1)


def nets(seed: int = 0) -> tuple[nn.Module, nn.Module]:
    torch.manual_seed(seed)
    net = nn.Sequential(nn.Linear(6, 16), nn.Tanh(), nn.Linear(16, 3))
    net.register_parameter("log_std", nn.Parameter(torch.zeros(3)))  # no grad in some steps
    return net, copy.deepcopy(net)


def train_step(net: nn.Module, opt, x: torch.Tensor, with_std: bool) -> None:
    opt.zero_grad(set_to_none=True)
    loss = (net(x) ** 2).mean() + (net.log_std.exp().sum() if with_std else 0.0)
    loss.backward()
    opt.step()


def test_adam_equals_torch_adam_bit_for_bit():
    ref, ours = nets()
    opt_ref = torch.optim.Adam(ref.parameters(), lr=3e-3, eps=1e-5)
    opt = Adam(ours.parameters(), lr=3e-3, eps=1e-5)
    gen = torch.Generator().manual_seed(1)
    for it in range(60):
        x = torch.randn(32, 6, generator=gen)
        for o in (opt_ref, opt):
            o.param_groups[0]["lr"] = 3e-3 * (1 - it / 60)  # as PPO's annealing
        train_step(ref, opt_ref, x, with_std=it >= 5)  # log_std has no state at first
        train_step(ours, opt, x, with_std=it >= 5)
    for a, b in zip(ref.parameters(), ours.parameters(), strict=True):
        assert torch.equal(a, b)
    sd_ref, sd = opt_ref.state_dict(), opt.state_dict()
    assert sd["param_groups"] == sd_ref["param_groups"]
    assert sd["state"].keys() == sd_ref["state"].keys()
    for i, entry in sd_ref["state"].items():
        for key, value in entry.items():
            ours_value = sd["state"][i][key]
            assert torch.equal(ours_value, value) and ours_value.dtype == value.dtype


@pytest.mark.parametrize("direction", ["torch_to_ours", "ours_to_torch"])
def test_state_dicts_load_either_way_and_continue_identically(direction):
    (a, b), x = nets(2), torch.randn(16, 6)
    first = torch.optim.Adam(a.parameters(), lr=1e-2) if direction == "torch_to_ours" \
        else Adam(a.parameters(), lr=1e-2)
    for _ in range(4):
        train_step(a, first, x, with_std=True)
    b.load_state_dict(a.state_dict())
    second = Adam(b.parameters(), lr=5.0) if direction == "torch_to_ours" \
        else torch.optim.Adam(b.parameters(), lr=5.0)
    second.load_state_dict(copy.deepcopy(first.state_dict()))
    assert second.param_groups[0]["lr"] == 1e-2  # the saved hyperparameters win
    for _ in range(4):
        train_step(a, first, x, with_std=True)
        train_step(b, second, x, with_std=True)
    for p, q in zip(a.parameters(), b.parameters(), strict=True):
        assert torch.equal(p, q)


def test_adam_refuses_a_state_that_does_not_fit():
    a, _ = nets()
    opt = Adam(a.parameters())
    train_step(a, opt, torch.randn(4, 6), with_std=True)
    other = Adam(nn.Linear(2, 2).parameters())
    with pytest.raises(ValueError, match="does not match"):
        other.load_state_dict(opt.state_dict())
    small = nn.Sequential(nn.Linear(6, 8), nn.Tanh(), nn.Linear(8, 3))
    small.register_parameter("log_std", nn.Parameter(torch.zeros(3)))
    with pytest.raises(ValueError, match="shape"):
        Adam(small.parameters()).load_state_dict(opt.state_dict())


def test_building_and_training_ppo_does_not_import_dynamo():
    code = (
        "import sys, torch\n"
        "sys.path.insert(0, 'tests')\n"
        "from test_ppo import make_ppo\n"
        "ppo = make_ppo('detached', num_envs=4)\n"
        "ppo.iterate()\n"
        "ppo.load_state_dict(ppo.state_dict())\n"
        "assert 'torch._dynamo' not in sys.modules, 'torch._dynamo was imported'\n"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=300, cwd=str(Path(__file__).resolve().parent.parent))
    assert res.returncode == 0, res.stderr[-2000:]


@pytest.mark.parametrize(("mode", "coef", "reads"), [
    ("none", 0.0, False), ("detached", 0.0, False), ("detached", 0.1, True),
    ("straight_through", 0.0, True), ("implicit", 0.0, True),
])
def test_update_reads_the_context_only_where_the_mode_needs_it(monkeypatch, mode, coef, reads):
    import bilevel.rl.ppo as ppo_module

    ppo = make_ppo(mode, num_envs=8, projection_coef=coef)
    rollout = ppo.collect()
    calls = []
    real = ppo_module.index_context
    monkeypatch.setattr(ppo_module, "index_context",
                        lambda ctx, idx: calls.append(1) or real(ctx, idx))
    ppo.update(rollout)
    assert bool(calls) == reads


@pytest.mark.parametrize("mode", ["none", "detached"])
def test_a_detached_update_is_the_same_without_the_stored_contexts(mode):
    results = []
    for drop in (False, True):
        ppo = make_ppo(mode, num_envs=8)
        rollout = ppo.collect()
        if drop:
            rollout.contexts = None
        stats = ppo.update(rollout)
        results.append((stats, [p.detach().clone() for p in ppo.policy.parameters()]))
    (s0, p0), (s1, p1) = results
    assert s0.keys() == s1.keys()
    for key in s0:
        assert s0[key] == s1[key] or (math.isnan(s0[key]) and math.isnan(s1[key])), key
    assert all(torch.equal(a, b) for a, b in zip(p0, p1, strict=True))
