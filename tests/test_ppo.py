"""PPO: GAE and bootstrapping, config validation, exact resume, all gradient modes, learning."""

from __future__ import annotations

import io
import math
from typing import Any

import pytest
import torch
from torch import Tensor, nn

from bilevel import QP, BilevelPolicy
from bilevel.rl.config import PPOConfig
from bilevel.rl.envs import BatchedEnv, index_context
from bilevel.rl.ppo import PPO
from bilevel.rl.rollout import compute_gae

torch.set_num_threads(1)


# =========================================================================== toy env
class PointEnv:
    """A batch of 2D points that must reach their targets.

    Observation: ``(target − pos, pos)``. Action: a velocity command; the physical limit
    is the box |v_i| ≤ 1 (the env clamps). Context for the lower level: a per-env speed
    box ``|v_i| ≤ vmax`` plus the half-plane ``v_x + v_y ≤ 1.2`` as ``(G, h)``. Reward:
    progress towards the target, −0.01 per step, +1 on success (terminated); episodes are
    truncated after ``max_steps``.
    """

    def __init__(
        self, num_envs: int = 16, max_steps: int = 16, seed: int = 0, device: str = "cpu"
    ) -> None:
        self.num_envs, self.obs_dim, self.act_dim = num_envs, 4, 2
        self.device = dev = torch.device(device)
        self.max_steps, self.dt, self.tol = max_steps, 0.25, 0.15
        self.gen = torch.Generator().manual_seed(seed)  # on the CPU, for any device
        self.pos = torch.zeros(num_envs, 2, device=dev)
        self.target = torch.zeros(num_envs, 2, device=dev)
        self.vmax = torch.ones(num_envs, device=dev)
        self.t = torch.zeros(num_envs, dtype=torch.long, device=dev)
        self.ep_return = torch.zeros(num_envs, device=dev)
        self.ep_length = torch.zeros(num_envs, device=dev)

    def _rand(self, *shape: int) -> Tensor:
        return torch.rand(*shape, generator=self.gen).to(self.device)

    def _respawn(self, mask: Tensor) -> None:
        n = int(mask.sum())
        self.pos[mask] = self._rand(n, 2) * 2 - 1
        self.target[mask] = self._rand(n, 2) * 2 - 1
        self.vmax[mask] = 0.6 + 0.4 * self._rand(n)
        self.t[mask] = 0
        self.ep_return[mask] = 0
        self.ep_length[mask] = 0

    def _obs(self) -> Tensor:
        return torch.cat([self.target - self.pos, self.pos], -1)

    def _context(self) -> dict[str, Tensor]:
        eye = torch.eye(2, device=self.device)
        G = torch.cat([eye, -eye, torch.ones(1, 2, device=self.device)])
        G = G.expand(self.num_envs, 5, 2)
        h = torch.cat([self.vmax.unsqueeze(-1).expand(-1, 4),
                       torch.full((self.num_envs, 1), 1.2, device=self.device)], -1)
        return {"G": G.clone(), "h": h}

    def reset(self, seed: int | None = None) -> tuple[Tensor, dict[str, Tensor]]:
        if seed is not None:
            self.gen.manual_seed(seed)
        self._respawn(torch.ones(self.num_envs, dtype=torch.bool, device=self.device))
        return self._obs(), self._context()

    def step(self, action: Tensor):
        before = (self.target - self.pos).norm(dim=-1)
        self.pos = self.pos + self.dt * action.clamp(-1, 1)
        after = (self.target - self.pos).norm(dim=-1)
        self.t += 1
        terminated = after < self.tol
        truncated = (self.t >= self.max_steps) & ~terminated
        reward = before - after - 0.01 + terminated.float()
        self.ep_return += reward
        self.ep_length += 1
        done = terminated | truncated
        info: dict[str, Any] = {
            "final_obs": self._obs(),
            "episode_metrics": {
                "return": self.ep_return.clone(),
                "length": self.ep_length.clone(),
                "success": terminated.float(),
            },
        }
        if bool(done.any()):
            self._respawn(done)
        return self._obs(), reward, terminated, truncated, self._context(), info

    def state_dict(self) -> dict[str, Tensor]:
        return {
            "pos": self.pos.clone(), "target": self.target.clone(), "vmax": self.vmax.clone(),
            "t": self.t.clone(), "ep_return": self.ep_return.clone(),
            "ep_length": self.ep_length.clone(), "gen": self.gen.get_state(),
        }

    def load_state_dict(self, state: dict[str, Tensor]) -> None:
        for key in ("pos", "target", "vmax", "t", "ep_return", "ep_length"):
            setattr(self, key, state[key].clone())
        self.gen.set_state(state["gen"])


def point_lower(y: Tensor, context: dict[str, Tensor]) -> QP:
    """Project the desired velocity onto the env's polytope: min ½‖z − y‖², Gz ≤ h."""
    eye = torch.eye(2, dtype=y.dtype, device=y.device)
    return QP.least_squares(eye, y, context["G"], context["h"])


def make_ppo(
    mode: str, num_envs: int = 16, seed: int = 0, device: str = "cpu",
    env_device: str | None = None, **overrides: Any,
) -> PPO:
    torch.manual_seed(seed)
    env = PointEnv(num_envs, seed=seed, device=env_device or device)
    policy = BilevelPolicy(
        env.obs_dim, env.act_dim, lower=None if mode == "none" else point_lower, gradient=mode,
        hidden=(32, 32),
    ).to(device)
    options = dict(num_steps=8, num_minibatches=4, update_epochs=4, learning_rate=3e-3,
                   gamma=0.95, anneal_lr=False, seed=seed)
    options.update(overrides)
    return PPO(policy, env, PPOConfig(**options))


def test_point_env_follows_protocol():
    env = PointEnv(4)
    assert isinstance(env, BatchedEnv)
    obs, ctx = env.reset(seed=1)
    assert obs.shape == (4, 4) and ctx["G"].shape == (4, 5, 2)
    assert index_context(ctx, torch.tensor([0, 2]))["h"].shape == (2, 5)


# =========================================================================== GAE
def test_compute_gae_matches_hand_computation():
    g, lam = 0.9, 0.8
    r = torch.tensor([[1.0], [2.0], [3.0], [4.0]])
    v = torch.tensor([[0.5], [1.5], [2.5], [3.5]])
    # Step 1 terminates, step 2 is truncated (successor value 7 from final_obs), step 3
    # runs on into the next rollout (successor value 9).
    nv = torch.tensor([[1.5], [123.0], [7.0], [9.0]])
    term = torch.tensor([[False], [True], [False], [False]])
    done = torch.tensor([[False], [True], [True], [False]])
    adv, ret = compute_gae(r, v, nv, term, done, g, lam)
    a3 = 4.0 + g * 9.0 - 3.5
    a2 = 3.0 + g * 7.0 - 2.5
    a1 = 2.0 - 1.5
    a0 = (1.0 + g * 1.5 - 0.5) + g * lam * a1
    torch.testing.assert_close(adv.squeeze(-1), torch.tensor([a0, a1, a2, a3]))
    torch.testing.assert_close(ret, adv + v)


class ScriptedEnv:
    """Deterministic 2-env stream. Env 0: terminates at step 1, is truncated at step 2.
    Env 1 never ends. Observations are step counters; final observations are 100 + k."""

    num_envs, obs_dim, act_dim = 2, 1, 1
    device = torch.device("cpu")

    def __init__(self) -> None:
        self.k = 0

    def _obs(self) -> Tensor:
        return torch.tensor([[float(self.k)], [float(10 + self.k)]])

    def reset(self, seed: int | None = None):
        self.k = 0
        return self._obs(), self._obs() * 3  # context = 3·obs, to check its alignment

    def step(self, action: Tensor):
        k = self.k
        reward = torch.tensor([1.0 + k, 0.5 * k])
        terminated = torch.tensor([k == 1, False])
        truncated = torch.tensor([k == 2, False])
        self.k += 1
        final_obs = self._obs()
        final_obs[0] = torch.where(terminated[0] | truncated[0], 100.0 + k, final_obs[0])
        return self._obs(), reward, terminated, truncated, self._obs() * 3, {
            "final_obs": final_obs,
            "episode_metrics": {"return": torch.tensor([5.0 + k, 0.0])},
        }


def test_collect_bootstraps_truncated_episodes_from_final_obs():
    env = ScriptedEnv()
    policy = BilevelPolicy(1, 1, gradient="none", hidden=(4,))
    policy.critic = nn.Linear(1, 1)
    with torch.no_grad():
        policy.critic.weight.fill_(2.0)
        policy.critic.bias.fill_(1.0)
    g, lam = 0.9, 0.8
    cfg = PPOConfig(num_steps=4, num_minibatches=1, gamma=g, gae_lambda=lam, norm_obs=False,
                    norm_reward=False)
    ro = PPO(policy, env, cfg).collect()

    def V(o: float) -> float:
        return 2.0 * o + 1.0

    # env 0: obs 0, 1, 2, 3; rewards 1, 2, 3, 4; terminated at 1, truncated at 2
    # (final_obs 102), last obs 4.
    a3 = 4.0 + g * V(4) - V(3)
    a2 = 3.0 + g * V(102) - V(2)
    a1 = 2.0 - V(1)
    a0 = 1.0 + g * V(1) - V(0) + g * lam * a1
    # env 1: obs 10..13, rewards 0, 0.5, 1, 1.5, last obs 14, never done.
    b, nxt = [0.0] * 4, 0.0
    for t in reversed(range(4)):
        nxt = 0.5 * t + g * V(11 + t) - V(10 + t) + g * lam * nxt
        b[t] = nxt
    expected = torch.tensor([[a0, b[0]], [a1, b[1]], [a2, b[2]], [a3, b[3]]])
    torch.testing.assert_close(ro.advantages, expected)
    torch.testing.assert_close(ro.returns, expected + ro.values)
    torch.testing.assert_close(ro.obs[:, :, 0], torch.tensor([[0.0, 10], [1, 11], [2, 12],
                                                              [3, 13]]))
    torch.testing.assert_close(ro.contexts, ro.obs * 3)  # stored with the obs it came with
    assert ro.terminated[:, 0].tolist() == [False, True, False, False]
    assert ro.dones[:, 0].tolist() == [False, True, True, False]
    torch.testing.assert_close(ro.episode_metrics["return"], torch.tensor([6.0, 7.0]))


# =========================================================================== config
@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("num_steps", 0), ("num_minibatches", -1), ("update_epochs", 1.5), ("gamma", 1.5),
        ("gae_lambda", -0.1), ("clip_coef", 0.0), ("max_grad_norm", -1.0),
        ("learning_rate", 0.0), ("learning_rate", math.nan), ("ent_coef", -0.1),
        ("vf_coef", math.inf), ("projection_coef", -1.0), ("target_kl", 0.0),
        ("clip_obs", 0.0), ("norm_obs", "yes"), ("seed", 0.5),
    ],
)
def test_config_rejects_bad_values(field: str, value: Any):
    with pytest.raises(ValueError, match=f"PPOConfig.{field}"):
        PPOConfig(**{field: value})


def test_ppo_rejects_mismatched_env_and_minibatches():
    env = PointEnv(4)
    with pytest.raises(ValueError, match="num_minibatches"):
        PPO(BilevelPolicy(4, 2, gradient="none"), env, PPOConfig(num_steps=2, num_minibatches=9))
    with pytest.raises(ValueError, match="obs_dim"):
        PPO(BilevelPolicy(3, 2, gradient="none"), env, PPOConfig(num_steps=2, num_minibatches=1))


# =========================================================================== resume
def _comparable(stats: dict[str, float]) -> dict[str, float]:
    return {k: v for k, v in stats.items() if k != "fps" and not k.startswith("time/")}


def test_state_dict_round_trip_resumes_identically():
    ppo = make_ppo("straight_through", num_envs=8, target_kl=0.5)
    ppo.total_steps = 10_000
    ppo.config.anneal_lr = True
    ppo.iterate()
    buffer = io.BytesIO()
    torch.save(ppo.state_dict(), buffer)
    stats_a = _comparable(ppo.iterate())
    params_a = [p.detach().clone() for p in ppo.policy.parameters()]

    buffer.seek(0)
    state = torch.load(buffer, weights_only=True)
    copy = make_ppo("straight_through", num_envs=8, seed=123, target_kl=0.5)
    copy.config.anneal_lr = True
    copy.load_state_dict(state)
    assert copy.global_step == 64 and copy.iteration == 1 and copy.total_steps == 10_000
    stats_b = _comparable(copy.iterate())
    assert stats_a.keys() == stats_b.keys()
    for key in stats_a:
        assert stats_a[key] == pytest.approx(stats_b[key], nan_ok=True, rel=1e-6, abs=1e-9), key
    for pa, pb in zip(params_a, copy.policy.parameters()):
        torch.testing.assert_close(pa, pb.detach(), rtol=0, atol=0)
    torch.testing.assert_close(copy.obs_rms.mean, ppo.obs_rms.mean)


# =========================================================================== modes
@pytest.mark.parametrize("mode", ["none", "detached", "straight_through", "implicit"])
def test_iterate_in_every_gradient_mode(mode: str):
    ppo = make_ppo(mode, num_envs=8, projection_coef=0.1)
    before = [p.detach().clone() for p in ppo.policy.parameters()]
    stats = ppo.iterate()
    for key in ("loss/policy", "loss/value", "loss/entropy", "approx_kl", "clipfrac",
                "explained_variance", "fps"):
        assert math.isfinite(stats[key]), key
    assert stats["steps"] == 64 and stats["iteration"] == 1
    changed = [not torch.equal(a, b) for a, b in zip(before, ppo.policy.parameters())]
    assert all(changed), "every parameter (actor, critic, log_std) should move"
    if mode == "none":
        assert "lower/unsolved_frac" not in stats
    else:
        assert stats["lower/unsolved_frac"] == 0.0
        assert 0.0 <= stats["lower/active_mean"] <= 5.0
        assert stats["loss/projection"] >= 0.0


def test_projection_penalty_pulls_the_detached_command_into_the_feasible_set():
    """The penalty DQCT's default training sets (``lower.projection_coef``): in detached
    mode z*(μ) is held fixed, so the term moves μ towards it. From the same start (μ ≈ 0,
    inside the box), six iterations without it let μ leave the feasible set (PointEnv's
    targets lie beyond the speed box: residual ‖z*(μ) − μ‖² 0.09–0.16 over seeds 0–2); with
    c = 10 it stays at 0.01–0.02."""

    def residual(ppo: PPO) -> float:
        obs, ctx = PointEnv(64, seed=7).reset(seed=7)
        with torch.no_grad():
            _, mu, _ = ppo.policy.mean(ppo.normalize_obs(obs), ctx)
            z, _ = ppo.policy.project(mu, ctx)
        return float(((z - mu) ** 2).sum(-1).mean())

    runs = {}
    for coef in (0.0, 10.0):
        ppo = make_ppo("detached", num_envs=16, projection_coef=coef)
        start = residual(ppo)
        for _ in range(6):
            ppo.iterate()
        runs[coef] = (start, residual(ppo))
    assert runs[0.0][0] == pytest.approx(runs[10.0][0])  # the same initial policy
    assert runs[10.0][1] < 0.5 * runs[0.0][1], runs


def test_implicit_gradient_reaches_actor_through_the_qp():
    """With the QP's Jacobian, the actor gets a policy gradient; the stored context is used."""
    ppo = make_ppo("implicit", num_envs=8)
    ro = ppo.collect()
    obs, samples = ro.obs.reshape(-1, 4), ro.samples.reshape(-1, 2)
    ctx = {k: v.reshape(-1, *v.shape[2:]) for k, v in ro.contexts.items()}
    ev = ppo.policy.evaluate(obs, ctx, samples)
    ev.log_prob.sum().backward()
    assert ppo.policy.actor[-1].weight.grad.abs().sum() > 0


# =========================================================================== learning
@pytest.mark.parametrize("mode", ["none", "implicit"])
def test_return_improves_on_point_env(mode: str):
    ppo = make_ppo(mode, num_envs=32, num_steps=16, num_minibatches=4, update_epochs=5,
                   learning_rate=1e-2, gamma=0.9, norm_reward=False)
    eval_env = PointEnv(32, seed=99)
    before = ppo.evaluate(eval_env, 32, seed=5)
    ppo.train(6 * 32 * 16)  # 6 iterations, ≈ 1 s (none) / 3 s (implicit)
    after = ppo.evaluate(eval_env, 32, seed=5)
    # Untrained: return ≈ −0.1, success ≈ 3 %; trained: ≈ 1.8 and ≈ 100 %.
    assert after["return"] > before["return"] + 1.0, (before, after)
    assert after["success"] > 0.8, (before, after)


# =========================================================================== devices
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.parametrize("env_device", ["cuda", "cpu"])
def test_cuda_iterate_and_resume(env_device: str):
    ppo = make_ppo("implicit", num_envs=8, device="cuda", env_device=env_device,
                   projection_coef=0.1)
    ppo.iterate()
    state = ppo.state_dict()
    buffer = io.BytesIO()
    torch.save(state, buffer)
    stats_a = _comparable(ppo.iterate())
    buffer.seek(0)
    copy = make_ppo("implicit", num_envs=8, device="cuda", env_device=env_device,
                    projection_coef=0.1)
    copy.load_state_dict(torch.load(buffer, weights_only=True))
    stats_b = _comparable(copy.iterate())
    for key in stats_a:
        assert stats_a[key] == pytest.approx(stats_b[key], nan_ok=True, rel=1e-5, abs=1e-7), key
    assert ppo.obs_rms.mean.device.type == "cuda"
    result = ppo.evaluate(PointEnv(4, seed=3, device=env_device), 4)
    assert math.isfinite(result["return"])
