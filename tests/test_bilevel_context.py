"""GymVectorAdapter: the context hook (raw observation → lower-level context) and the
explicit, reported action clip."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import torch

from bilevel.rl.envs import GymVectorAdapter


class Recorder(gym.Env):
    """A 3-step episode; the observation counts steps, the last action sent is kept."""

    observation_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float64)
    action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)

    def __init__(self) -> None:
        self.t, self.sent = 0, None

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return np.array([0.0, 10.0]), {}

    def step(self, action):
        self.sent = np.array(action, copy=True)
        self.t += 1
        return np.array([float(self.t), 10.0 + self.t]), 1.0, self.t >= 3, False, {}


def make(num_envs: int = 2, **kwargs) -> GymVectorAdapter:
    vec = gym.vector.SyncVectorEnv(
        [Recorder for _ in range(num_envs)],
        autoreset_mode=gym.vector.AutoresetMode.SAME_STEP,
    )
    return GymVectorAdapter(vec, **kwargs)


def test_context_is_built_from_the_raw_observation_at_reset_and_after_autoreset():
    seen = []

    def context_fn(obs: np.ndarray, info: dict) -> torch.Tensor:
        seen.append(obs.copy())
        return torch.as_tensor(obs[:, 1:2] * 2)

    env = make(context_fn=context_fn)
    obs, ctx = env.reset(seed=0)
    assert ctx.shape == (2, 1) and ctx.dtype == torch.float64
    torch.testing.assert_close(ctx, torch.full((2, 1), 20.0, dtype=torch.float64))
    for t in range(1, 4):
        obs, _, term, _, ctx, info = env.step(torch.zeros(2, 2))
        # the episode ends at t = 3: the context is the new episode's, as the observation
        expected = 20.0 if t == 3 else 2 * (10.0 + t)
        torch.testing.assert_close(ctx, torch.full((2, 1), expected, dtype=torch.float64))
        torch.testing.assert_close(obs[:, 1], torch.full((2,), expected / 2))
    # and, where an episode ended, the context at its true last observation, from the hook
    # called once more on that observation (off-policy learners bootstrap with it)
    torch.testing.assert_close(info["final_context"], torch.full((2, 1), 26.0, dtype=torch.float64))
    assert bool(term.all()) and len(seen) == 5
    np.testing.assert_array_equal(seen[-1][:, 1], [13.0, 13.0])


def test_default_context_is_none_and_clipping_is_reported():
    env = make()
    _, ctx = env.reset(seed=0)
    assert ctx is None
    _, _, _, _, ctx, info = env.step(torch.tensor([[0.5, 0.5], [3.0, -0.2]]))
    assert ctx is None
    assert info["action_clipped"].tolist() == [False, True]
    np.testing.assert_allclose(env.env.envs[1].sent, [1.0, -0.2], rtol=1e-6)


def test_clip_actions_false_sends_the_action_unchanged():
    env = make(clip_actions=False)
    env.reset(seed=0)
    _, _, _, _, _, info = env.step(torch.tensor([[0.5, 0.5], [3.0, -0.2]]))
    assert not bool(info["action_clipped"].any())
    np.testing.assert_allclose(env.env.envs[1].sent, [3.0, -0.2], rtol=1e-6)


def test_make_passes_the_hook_through():
    env = GymVectorAdapter.make("Pendulum-v1", 3, clip_actions=False,
                                context_fn=lambda obs, info: torch.as_tensor(obs[:, 2]))
    obs, ctx = env.reset(seed=1)
    torch.testing.assert_close(ctx.float(), obs[:, 2])
    assert env.clip_actions is False
    env.close()
