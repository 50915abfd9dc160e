"""SAC: config validation, the replay buffer, how each gradient mode enters the actor and the
critic, reproducible seeds, exact resume, every mode iterating on the point env."""

from __future__ import annotations

import io
import math
from typing import Any

import pytest
import torch

from bilevel import QP, QPLayer
from bilevel.rl.replay import ReplayBuffer
from bilevel.rl.sac import SAC
from bilevel.rl.sac_config import SACConfig
from bilevel.rl.sac_policy import BilevelActor, TwinCritic
from tests.test_ppo import PointEnv, point_lower

torch.set_num_threads(1)
MODES = ("none", "detached", "straight_through", "implicit")


def make_sac(mode: str, num_envs: int = 4, seed: int = 0, **overrides: Any) -> SAC:
    torch.manual_seed(seed)
    env = PointEnv(num_envs, seed=seed)
    actor = BilevelActor(env.obs_dim, env.act_dim, None if mode == "none" else point_lower,
                         gradient=mode, hidden=(32, 32))
    options = dict(buffer_size=1000, batch_size=32, learning_starts=16, seed=seed)
    options.update(overrides)
    return SAC(actor, env, SACConfig(**options))


# =========================================================================== config
@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("buffer_size", 0), ("batch_size", 1.5), ("learning_starts", -1), ("train_freq", 0),
        ("gradient_steps", True), ("policy_frequency", 0), ("target_frequency", -2),
        ("gamma", 1.5), ("tau", 0.0), ("tau", 1.1), ("actor_lr", 0.0), ("critic_lr", math.nan),
        ("alpha_lr", -1.0), ("adam_eps", math.inf), ("alpha", -0.1), ("autotune", "yes"),
        ("target_entropy", math.nan), ("max_grad_norm", 0.0), ("seed", 0.5),
    ],
)
def test_config_rejects_bad_values(field: str, value: Any):
    with pytest.raises(ValueError, match=f"SACConfig.{field}"):
        SACConfig(**{field: value})


def test_config_rejects_zero_alpha_only_with_autotune():
    with pytest.raises(ValueError, match="SACConfig.alpha"):
        SACConfig(alpha=0.0)
    assert SACConfig(alpha=0.0, autotune=False).alpha == 0.0


def test_sac_rejects_mismatched_env_buffer_and_modes():
    env = PointEnv(4)
    with pytest.raises(ValueError, match="obs_dim"):
        SAC(BilevelActor(3, 2, gradient="none"), env)
    with pytest.raises(ValueError, match="buffer_size"):
        SAC(BilevelActor(4, 2, gradient="none"), env, SACConfig(buffer_size=2))
    with pytest.raises(ValueError, match="needs a lower level"):
        BilevelActor(4, 2, gradient="implicit")
    with pytest.raises(ValueError, match="needs a layer that differentiates"):
        BilevelActor(4, 2, point_lower, gradient="implicit", layer=QPLayer("native", "detached"))
    with pytest.raises(ValueError, match="unknown gradient mode"):
        BilevelActor(4, 2, point_lower, gradient="exact")  # type: ignore[arg-type]


# =========================================================================== replay
def test_replay_buffer_keeps_both_actions_and_aligned_contexts():
    buf = ReplayBuffer(5, obs_dim=1, act_dim=1)
    for k in range(3):  # 3 × 2 transitions into 5 slots: the first one is overwritten
        obs = torch.tensor([[10.0 * k], [10.0 * k + 1]])
        ctx = {"c": obs * 3, "d": obs.double()}
        buf.add(obs, ctx, obs + 0.5, obs + 0.25, obs[:, 0], obs + 100, {"c": obs * 7,
                "d": obs.double()}, torch.tensor([k == 2, False]))
    assert len(buf) == 5 and buf.pos == 1
    torch.testing.assert_close(buf.obs[:, 0], torch.tensor([21.0, 1.0, 10.0, 11.0, 20.0]))
    torch.testing.assert_close(buf.sample, buf.obs + 0.5)
    torch.testing.assert_close(buf.action, buf.obs + 0.25)
    torch.testing.assert_close(buf.context["c"], buf.obs * 3)
    torch.testing.assert_close(buf.next_context["c"], buf.obs * 7)
    assert buf.context["d"].dtype == torch.float64
    batch = buf.sample_batch(64)
    torch.testing.assert_close(batch.context["c"], batch.obs * 3)
    torch.testing.assert_close(batch.next_obs, batch.obs + 100)
    torch.testing.assert_close(batch.terminated, batch.obs[:, 0] == 20)

    copy = ReplayBuffer(5, obs_dim=1, act_dim=1)
    copy.load_state_dict(torch.load(_roundtrip(buf.state_dict()), weights_only=True))
    assert (copy.pos, copy.size) == (buf.pos, buf.size)
    for key in ("obs", "sample", "action", "reward", "next_obs", "terminated"):
        torch.testing.assert_close(getattr(copy, key), getattr(buf, key))
    torch.testing.assert_close(copy.context["d"], buf.context["d"])
    with pytest.raises(ValueError, match="a context or none"):
        buf.add(obs, None, obs, obs, obs[:, 0], obs, None, torch.tensor([False, False]))


def _roundtrip(state: dict[str, Any]) -> io.BytesIO:
    buffer = io.BytesIO()
    torch.save(state, buffer)
    buffer.seek(0)
    return buffer


# =========================================================================== modes
def box_lower(y: torch.Tensor, context: None) -> QP:
    """z* = argmin ½‖z − y‖² s.t. |z_i| ≤ 0.5: the projection onto a box."""
    eye = torch.eye(y.shape[1], dtype=y.dtype)
    G = torch.cat([eye, -eye])
    return QP.least_squares(eye, y, G, torch.full((2 * y.shape[1],), 0.5, dtype=y.dtype))


def _actor_gradient(mode: str, sample: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(the actor's action, ∂(Σ Q(s, actor_action))/∂sample) for a fixed linear critic
    Q = c · action; the sample is a leaf standing in for the reparameterised a(φ)."""
    actor = BilevelActor(1, 2, None if mode == "none" else box_lower, gradient=mode,
                         hidden=(4,))
    a = sample.clone().requires_grad_(True)
    action = actor.actor_action(a, None)
    (action * torch.tensor([1.0, -2.0])).sum().backward()
    assert a.grad is not None
    return action.detach(), a.grad


def test_actor_gradient_through_the_projection_per_mode():
    """Coordinate 0 of the first sample is outside the box (|a₀| = 0.9 > 0.5, its box row
    active), the second sample lies inside. ``detached`` acts on a and gets ∂Q/∂a with no
    trace of the projection (as mode ``none``); ``straight_through`` acts on z*(a) with the
    identity Jacobian (the same gradient); ``implicit`` acts on z*(a) with the exact
    Jacobian, which is 0 along the active row: no gradient pushes a₀ further out."""
    sample = torch.tensor([[0.9, 0.1], [0.2, -0.3]])
    projected = torch.tensor([[0.5, 0.1], [0.2, -0.3]])
    c = torch.tensor([1.0, -2.0]).expand(2, 2)
    act = {mode: _actor_gradient(mode, sample) for mode in MODES}
    for mode in ("none", "detached"):
        torch.testing.assert_close(act[mode][0], sample)
        torch.testing.assert_close(act[mode][1], c)
    for mode in ("straight_through", "implicit"):
        torch.testing.assert_close(act[mode][0], projected)
    torch.testing.assert_close(act["straight_through"][1], c)
    torch.testing.assert_close(act["implicit"][1], torch.tensor([[0.0, -2.0], [1.0, -2.0]]))


def test_modes_differ_where_the_constraint_binds_and_agree_where_it_does_not():
    """The actor's parameter gradient of the SAC actor loss, same weights, critic and
    noise in every mode: with the box active on some samples implicit, straight-through
    and detached differ pairwise; with every sample inside (a box of 10) they coincide."""

    def grads(mode: str, bound: float) -> torch.Tensor:
        def lower(y: torch.Tensor, context: None) -> QP:
            eye = torch.eye(2, dtype=y.dtype)
            return QP.least_squares(eye, y, torch.cat([eye, -eye]),
                                    torch.full((4,), bound, dtype=y.dtype))

        torch.manual_seed(3)
        actor = BilevelActor(3, 2, lower, gradient=mode, hidden=(16,))  # type: ignore[arg-type]
        critic = TwinCritic(3, 2, hidden=(16,))
        obs = torch.randn(64, 3)
        sample, logp = actor.sample(obs)
        q1, q2 = critic(obs, actor.actor_action(sample, None))
        (0.2 * logp - torch.min(q1, q2)).mean().backward()
        return torch.cat([p.grad.flatten() for p in actor.parameters() if p.grad is not None])

    tight = {mode: grads(mode, 0.3) for mode in ("detached", "straight_through", "implicit")}
    loose = {mode: grads(mode, 10.0) for mode in ("detached", "straight_through", "implicit")}
    for a, b in (("detached", "straight_through"), ("detached", "implicit"),
                 ("straight_through", "implicit")):
        assert (tight[a] - tight[b]).abs().max() > 1e-3, (a, b)
        torch.testing.assert_close(loose[a], loose[b])


def test_critic_learns_on_the_executed_action_where_the_gradient_crosses_the_lower_level():
    sample, executed = torch.zeros(2, 2), torch.ones(2, 2)
    for mode in MODES:
        actor = BilevelActor(1, 2, None if mode == "none" else box_lower, gradient=mode,
                             hidden=(4,))
        chosen = actor.critic_action(sample, executed)
        assert chosen is (executed if mode in ("straight_through", "implicit") else sample)
        target = actor.target_action(torch.tensor([[0.9, -0.1]]), None)
        expected = [[0.9, -0.1]] if mode in ("none", "detached") else [[0.5, -0.1]]
        torch.testing.assert_close(target, torch.tensor(expected))


# =========================================================================== training
@pytest.mark.parametrize("mode", MODES)
def test_iterate_in_every_gradient_mode(mode: str):
    sac = make_sac(mode)
    for _ in range(3):  # 12 steps of random samples: no update before learning_starts = 16
        stats = sac.iterate()
        assert "loss/critic" not in stats
    before = [p.detach().clone() for p in sac.actor.parameters()]
    critic_before = [p.detach().clone() for p in sac.critic.parameters()]
    for _ in range(6):  # 6 critic updates, the actor's every second (policy_frequency 2)
        stats = sac.iterate()
    for key in ("loss/critic", "loss/actor", "loss/alpha", "q_mean", "entropy", "alpha"):
        assert math.isfinite(stats[key]), key
    assert stats["steps"] == 36 and sac.num_updates == 6
    assert all(not torch.equal(a, b) for a, b in zip(before, sac.actor.parameters()))
    assert all(not torch.equal(a, b) for a, b in zip(critic_before, sac.critic.parameters()))
    buf = sac.buffer
    if mode == "none":
        assert "lower/unsolved_frac" not in stats
        torch.testing.assert_close(buf.action[:36], buf.sample[:36])
    else:  # every executed action lies in the env's polytope; the sample need not
        assert stats["lower/unsolved_frac"] == 0.0
        G, h = buf.context["G"][:36], buf.context["h"][:36]
        excess = (G @ buf.action[:36].unsqueeze(-1)).squeeze(-1) - h
        assert float(excess.max()) <= 1e-5
        assert not torch.allclose(buf.action[:36], buf.sample[:36])


def test_same_seed_gives_identical_runs_and_another_seed_does_not():
    def run(seed: int) -> tuple[list[dict[str, float]], list[torch.Tensor]]:
        sac = make_sac("implicit", seed=seed)
        history = sac.train(48, log_every=16)
        return [_comparable(h) for h in history], [p.detach() for p in sac.actor.parameters()]

    (h_a, p_a), (h_b, p_b), (_, p_c) = run(0), run(0), run(1)
    assert h_a == h_b and len(h_a) == 3
    for a, b in zip(p_a, p_b):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert any(not torch.equal(a, c) for a, c in zip(p_a, p_c))


def _comparable(stats: dict[str, float]) -> dict[str, float]:
    return {k: v for k, v in stats.items()
            if k != "fps" and not k.startswith(("time/", "projection/us"))}


@pytest.mark.parametrize("mode", ["straight_through", "implicit"])
def test_state_dict_round_trip_resumes_identically(mode: str):
    sac = make_sac(mode, policy_frequency=2, target_frequency=2)
    for _ in range(6):
        sac.iterate()
    state = _roundtrip(sac.state_dict())
    stats_a = [_comparable(sac.iterate()) for _ in range(3)]

    copy = make_sac(mode, seed=123, policy_frequency=2, target_frequency=2)
    copy.load_state_dict(torch.load(state, weights_only=True))
    assert (copy.global_step, copy.iteration, copy.num_updates) == (24, 6, 3)
    stats_b = [_comparable(copy.iterate()) for _ in range(3)]
    assert stats_a == stats_b
    for net in ("actor", "critic", "critic_target"):
        for pa, pb in zip(getattr(sac, net).parameters(), getattr(copy, net).parameters()):
            torch.testing.assert_close(pa, pb, rtol=0, atol=0)
    assert copy.alpha == sac.alpha
    torch.testing.assert_close(copy.buffer.obs, sac.buffer.obs, rtol=0, atol=0)


def test_train_windows_and_evaluate():
    sac = make_sac("straight_through")
    history = sac.train(40, log_every=16)
    assert [h["steps"] for h in history] == [16.0, 32.0, 40.0]
    assert all(h["fps"] > 0 for h in history)
    result = sac.evaluate(PointEnv(4, seed=9), 4, seed=1)
    assert result["episodes"] == 4 and math.isfinite(result["return"])
    with pytest.raises(ValueError, match="total_steps"):
        sac.train(0)
