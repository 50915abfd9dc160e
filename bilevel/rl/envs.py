"""The batched-environment protocol PPO trains on, context helpers, and a gymnasium adapter.

A :class:`BatchedEnv` steps ``num_envs`` environments at once, all as torch tensors:

- ``reset(seed=None) -> (obs, context)`` with ``obs`` of shape ``(N, obs_dim)``;
- ``step(action) -> (obs, reward, terminated, truncated, context, info)`` with ``action``
  ``(N, act_dim)``, ``reward`` ``(N,)`` float, ``terminated`` / ``truncated`` ``(N,)`` bool.

**Autoreset, same step**: where an episode ends, ``step`` has already reset that
environment, and the returned ``obs`` / ``context`` are the first ones of the *new*
episode. The true last observation is in ``info["final_obs"]`` (``(N, obs_dim)``; equal to
``obs`` where the episode goes on), so a *truncated* episode can be bootstrapped with
V(final_obs); an environment with a context may also give the context at the true last
observation in ``info["final_context"]`` (off-policy learners project their bootstrap
action with it; :class:`GymVectorAdapter` does). ``info.get("episode_metrics")`` is an
optional ``dict[str, Tensor (N,)]`` whose entries are meaningful where
``terminated | truncated`` (e.g. ``"return"``, ``"length"``, ``"success"``); PPO averages
them over the episodes that finished.

``context`` is whatever the policy's lower level needs to build its QP from (obstacles,
limits, ...): ``None``, a tensor, or a ``dict[str, Tensor]``, always batched along dim 0.
The helpers :func:`index_context`, :func:`stack_contexts`, :func:`cat_contexts` and
:func:`map_context` treat the three forms alike.

The protocol itself has no gymnasium dependency; :class:`GymVectorAdapter` wraps a
``gymnasium.vector.VectorEnv`` (Box observation and action spaces) into it. Its
``context_fn`` hook builds the lower level's context from the *raw* observation and info
(PPO normalises the observation the policy sees, so a constraint that depends on, say, a
joint velocity must read it here), and ``clip_actions=False`` sends the policy's action
unchanged (a post-projection clip would silently break constraints other than the box).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch
from torch import Tensor

from bilevel.rl.policy import Context

ContextFn = Callable[[np.ndarray, dict[str, Any]], Context]
"""``context_fn(obs, info) -> context``: ``obs`` the raw observations ``(N, obs_dim)``
(float64, the first of the new episode where one ended), ``info`` the vector env's info."""

__all__ = [
    "BatchedEnv", "Context", "ContextFn", "GymVectorAdapter", "cat_contexts", "index_context",
    "map_context", "stack_contexts",
]


@runtime_checkable
class BatchedEnv(Protocol):
    """What :class:`~bilevel.rl.ppo.PPO` needs from an environment (see the module docstring).

    Optionally an environment may offer ``state_dict() -> dict`` and
    ``load_state_dict(state)`` (tensors and plain Python values only): PPO then saves it
    in its checkpoints so that training resumes exactly.
    """

    num_envs: int
    obs_dim: int
    act_dim: int
    device: torch.device

    def reset(self, seed: int | None = None) -> tuple[Tensor, Context]:
        """Reset every environment; returns ``obs (N, obs_dim)`` and the context."""
        ...

    def step(
        self, action: Tensor
    ) -> tuple[Tensor, Tensor, Tensor, Tensor, Context, dict[str, Any]]:
        """Advance every environment by one step, autoresetting those that end."""
        ...


# ---------------------------------------------------------------------- contexts
def map_context(context: Context, fn: Callable[[Tensor], Tensor]) -> Context:
    """Apply ``fn`` to every tensor of a context (``None`` stays ``None``)."""
    if context is None:
        return None
    if isinstance(context, Tensor):
        return fn(context)
    return {key: fn(value) for key, value in context.items()}


def index_context(context: Context, idx: Tensor | slice | int) -> Context:
    """The context of a subset of the batch (indexing dim 0)."""
    return map_context(context, lambda x: x[idx])


def _combine(contexts: Sequence[Context], op: Callable[[list[Tensor]], Tensor]) -> Context:
    if len(contexts) == 0:
        raise ValueError("cannot combine an empty sequence of contexts")
    first = contexts[0]
    if first is None:
        if any(c is not None for c in contexts):
            raise ValueError("cannot combine None contexts with non-None ones")
        return None
    if isinstance(first, Tensor):
        if not all(isinstance(c, Tensor) for c in contexts):
            raise TypeError("cannot combine tensor contexts with other kinds")
        return op(list(contexts))  # type: ignore[arg-type]
    keys = set(first.keys())
    for c in contexts:
        if not isinstance(c, Mapping) or set(c.keys()) != keys:
            raise ValueError(f"contexts must all be dicts with the keys {sorted(keys)}")
    return {key: op([c[key] for c in contexts]) for key in first}  # type: ignore[index]


def stack_contexts(contexts: Sequence[Context], dim: int = 0) -> Context:
    """Stack contexts along a new dimension (e.g. time: T contexts of N → (T, N, ...))."""
    return _combine(contexts, lambda xs: torch.stack(xs, dim))


def cat_contexts(contexts: Sequence[Context], dim: int = 0) -> Context:
    """Concatenate contexts along an existing dimension (dim 0 = the batch)."""
    return _combine(contexts, lambda xs: torch.cat(xs, dim))


# ---------------------------------------------------------------------- gymnasium
class GymVectorAdapter:
    """A ``gymnasium.vector.VectorEnv`` seen as a :class:`BatchedEnv` of torch tensors.

    Observations and actions must be Box spaces (flattened to vectors). Actions are
    clipped to the action space's bounds before they are sent unless ``clip_actions`` is
    false; either way ``info["action_clipped"]`` ``(N,)`` says where the action sent
    differs from the one given (always ``False`` without clipping), so a clip is never
    silent. The context is ``context_fn(raw obs, info)`` (``None`` without a hook).
    Episode returns and lengths are accumulated here and reported in
    ``info["episode_metrics"]`` as ``"return"`` and ``"length"``.

    Autoreset: with ``AutoresetMode.SAME_STEP`` (what :meth:`make` creates) the final
    observations come from the vector env's ``info["final_obs"]``. With ``NEXT_STEP`` or
    ``DISABLED`` the adapter resets the finished environments itself right away
    (``reset(options={"reset_mask": done})``), so the protocol's same-step semantics hold
    in every mode and no step is wasted on a reset.

    Args:
        env: the vector environment.
        device: where the returned tensors live (the policy may live elsewhere; PPO moves).
        dtype: floating dtype of observations and rewards.
        context_fn: the lower level's context from the raw observations and the vector
            env's info (:data:`ContextFn`); ``None`` gives ``context=None``.
        clip_actions: clip actions to the action space's bounds before sending them.
    """

    def __init__(
        self,
        env: Any,
        device: torch.device | str = "cpu",
        dtype: torch.dtype = torch.float32,
        context_fn: ContextFn | None = None,
        clip_actions: bool = True,
    ) -> None:
        import gymnasium as gym

        obs_space = getattr(env, "single_observation_space", None)
        act_space = getattr(env, "single_action_space", None)
        if not isinstance(obs_space, gym.spaces.Box):
            raise TypeError(f"GymVectorAdapter needs a Box observation space, got {obs_space}")
        if not isinstance(act_space, gym.spaces.Box):
            raise TypeError(f"GymVectorAdapter needs a Box action space, got {act_space}")
        mode = env.metadata.get("autoreset_mode", gym.vector.AutoresetMode.NEXT_STEP)
        self.autoreset_mode = gym.vector.AutoresetMode(mode)
        self.env = env
        self.num_envs = int(env.num_envs)
        self.obs_dim = int(np.prod(obs_space.shape))
        self.act_dim = int(np.prod(act_space.shape))
        self.device = torch.device(device)
        self.dtype = dtype
        self.context_fn = context_fn
        self.clip_actions = bool(clip_actions)
        self._act_shape = (self.num_envs, *act_space.shape)
        self._act_dtype = act_space.dtype
        self._low = np.broadcast_to(act_space.low, act_space.shape).reshape(-1).copy()
        self._high = np.broadcast_to(act_space.high, act_space.shape).reshape(-1).copy()
        self.action_low = torch.as_tensor(self._low, dtype=dtype)
        self.action_high = torch.as_tensor(self._high, dtype=dtype)
        self._ep_return = np.zeros(self.num_envs, dtype=np.float64)
        self._ep_length = np.zeros(self.num_envs, dtype=np.int64)

    @classmethod
    def make(
        cls,
        env_id: str,
        num_envs: int,
        device: torch.device | str = "cpu",
        vectorization_mode: str = "sync",
        context_fn: ContextFn | None = None,
        clip_actions: bool = True,
        **kwargs: Any,
    ) -> GymVectorAdapter:
        """``gym.make_vec(env_id, num_envs, ...)`` with same-step autoreset, adapted
        (``context_fn`` and ``clip_actions`` as in the constructor)."""
        import gymnasium as gym

        env = gym.make_vec(
            env_id,
            num_envs=num_envs,
            vectorization_mode=vectorization_mode,
            vector_kwargs={"autoreset_mode": gym.vector.AutoresetMode.SAME_STEP},
            **kwargs,
        )
        return cls(env, device=device, context_fn=context_fn, clip_actions=clip_actions)

    def _obs(self, obs: np.ndarray) -> Tensor:
        obs = np.asarray(obs).reshape(self.num_envs, self.obs_dim)
        return torch.as_tensor(obs, device=self.device).to(self.dtype)

    def _context(self, obs: np.ndarray, info: dict[str, Any]) -> Context:
        if self.context_fn is None:
            return None
        raw = np.asarray(obs, dtype=np.float64).reshape(self.num_envs, self.obs_dim)
        return map_context(self.context_fn(raw, info), lambda x: x.to(self.device))

    def reset(self, seed: int | None = None) -> tuple[Tensor, Context]:
        obs, info = self.env.reset(seed=seed)
        self._ep_return[:] = 0.0
        self._ep_length[:] = 0
        return self._obs(obs), self._context(obs, info)

    def step(
        self, action: Tensor
    ) -> tuple[Tensor, Tensor, Tensor, Tensor, Context, dict[str, Any]]:
        import gymnasium as gym

        act = action.detach().to("cpu", torch.float64).numpy().reshape(self.num_envs, -1)
        if self.clip_actions:
            clipped = np.clip(act, self._low, self._high)
            changed = (clipped != act).any(axis=1)
            act = clipped
        else:
            changed = np.zeros(self.num_envs, dtype=bool)
        act = act.astype(self._act_dtype)
        obs, reward, terminated, truncated, gym_info = self.env.step(act.reshape(self._act_shape))
        reward = np.asarray(reward, dtype=np.float64).reshape(self.num_envs)
        terminated = np.asarray(terminated, dtype=bool).reshape(self.num_envs)
        truncated = np.asarray(truncated, dtype=bool).reshape(self.num_envs)
        done = terminated | truncated
        obs = np.array(obs, copy=True).reshape(self.num_envs, self.obs_dim)
        final_obs = obs.copy()
        if done.any():
            if self.autoreset_mode == gym.vector.AutoresetMode.SAME_STEP:
                mask = np.asarray(gym_info["_final_obs"], dtype=bool)
                for i in np.flatnonzero(mask):
                    final_obs[i] = np.asarray(gym_info["final_obs"][i]).reshape(-1)
            else:  # NEXT_STEP / DISABLED: reset the finished environments now
                new_obs, _ = self.env.reset(options={"reset_mask": done.copy()})
                new_obs = np.asarray(new_obs).reshape(self.num_envs, self.obs_dim)
                obs[done] = new_obs[done]
        self._ep_return += reward
        self._ep_length += 1
        metrics = {
            "return": torch.as_tensor(self._ep_return, device=self.device).to(self.dtype),
            "length": torch.as_tensor(self._ep_length, device=self.device).to(self.dtype),
        }
        self._ep_return[done] = 0.0
        self._ep_length[done] = 0
        context = self._context(obs, gym_info)
        # The context at the true last observation (the new episode's where one ended).
        final_context = self._context(final_obs, gym_info) if done.any() else context
        info = {
            "final_obs": self._obs(final_obs),
            "final_context": final_context,
            "episode_metrics": metrics,
            "gym_info": gym_info,
            "action_clipped": torch.as_tensor(changed, device=self.device),
        }
        return (
            self._obs(obs),
            torch.as_tensor(reward, device=self.device).to(self.dtype),
            torch.as_tensor(terminated, device=self.device),
            torch.as_tensor(truncated, device=self.device),
            context,
            info,
        )

    def close(self) -> None:
        self.env.close()
