"""``ReplayBuffer``: the transitions an off-policy upper level learns from.

Why both actions: with a lower level the policy's *sample* ``a`` and the *executed* action
``z*(a)`` differ. The critic learns on whichever the gradient mode says the environment
received (the executed action where ∂/∂φ crosses the lower level, the sample where the
lower level is part of the environment: :mod:`bilevel.rl.sac`), and keeping both lets a
run report how far the projection moved the actions it learnt from. Contexts are kept
with the observations they came with (and the successor's with the successor), so a
sampled minibatch rebuilds the same lower-level problems the actions were projected with.

Storage is a ring of preallocated tensors on one device; a context (``None``, a tensor or
a ``dict`` of tensors, batched along dim 0) is allocated on the first :meth:`add`. Sampling
draws from torch's global generator, so a seeded run samples the same minibatches.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from bilevel.rl.envs import index_context, map_context
from bilevel.rl.policy import Context


@dataclass
class Batch:
    """A minibatch of transitions (every tensor leads with the batch)."""

    obs: Tensor  # (B, obs_dim)
    context: Context  # the lower level's context at obs
    sample: Tensor  # (B, act_dim) the policy's action a
    action: Tensor  # (B, act_dim) the executed action z*(a)
    reward: Tensor  # (B,)
    next_obs: Tensor  # (B, obs_dim) the true successor (final_obs where an episode ended)
    next_context: Context  # the context at next_obs
    terminated: Tensor  # (B,) bool: no bootstrap


class ReplayBuffer:
    """A ring buffer of ``capacity`` transitions on ``device``.

    Args:
        capacity: transitions kept; the oldest are overwritten.
        obs_dim, act_dim: sizes of an observation and of an action.
        device: where the transitions live (the learner's device).
        dtype: floating dtype of observations, actions and rewards (contexts keep theirs).
    """

    def __init__(self, capacity: int, obs_dim: int, act_dim: int,
                 device: torch.device | str = "cpu", dtype: torch.dtype = torch.float32) -> None:
        if isinstance(capacity, bool) or not isinstance(capacity, int) or capacity < 1:
            raise ValueError(f"capacity must be a positive integer, got {capacity!r}")
        self.capacity, self.device = capacity, torch.device(device)
        zeros = lambda *shape: torch.zeros(capacity, *shape, device=self.device,  # noqa: E731
                                           dtype=dtype)
        self.obs, self.next_obs = zeros(obs_dim), zeros(obs_dim)
        self.sample, self.action = zeros(act_dim), zeros(act_dim)
        self.reward = zeros()
        self.terminated = torch.zeros(capacity, dtype=torch.bool, device=self.device)
        self.context: Context = None
        self.next_context: Context = None
        self._has_context: bool | None = None  # fixed by the first add
        self.pos = 0  # the next slot to write
        self.size = 0  # transitions held

    def __len__(self) -> int:
        return self.size

    def _alloc(self, context: Context) -> Context:
        return map_context(context, lambda x: torch.zeros(
            self.capacity, *x.shape[1:], dtype=x.dtype, device=self.device))

    def add(self, obs: Tensor, context: Context, sample: Tensor, action: Tensor,
            reward: Tensor, next_obs: Tensor, next_context: Context,
            terminated: Tensor) -> None:
        """Store a batch of ``N`` transitions (one per environment)."""
        n = obs.shape[0]
        if n > self.capacity:
            raise ValueError(f"a batch of {n} transitions exceeds the capacity {self.capacity}")
        if self._has_context is None:
            self._has_context = context is not None
            self.context, self.next_context = self._alloc(context), self._alloc(next_context)
        elif self._has_context != (context is not None):
            raise ValueError("the replay buffer's transitions must all have a context or none")
        idx = (torch.arange(n, device=self.device) + self.pos) % self.capacity
        for store, value in ((self.obs, obs), (self.sample, sample), (self.action, action),
                             (self.reward, reward), (self.next_obs, next_obs),
                             (self.terminated, terminated)):
            store[idx] = value.detach().to(self.device, store.dtype)
        for stores, values in ((self.context, context), (self.next_context, next_context)):
            if stores is None:
                continue
            if isinstance(stores, Tensor):
                assert isinstance(values, Tensor)
                stores[idx] = values.to(self.device, stores.dtype)
            else:
                assert isinstance(values, dict)
                for key, store in stores.items():
                    store[idx] = values[key].to(self.device, store.dtype)
        self.pos = (self.pos + n) % self.capacity
        self.size = min(self.size + n, self.capacity)

    def sample_batch(self, batch_size: int) -> Batch:
        """``batch_size`` transitions drawn uniformly with replacement."""
        if self.size == 0:
            raise ValueError("cannot sample from an empty replay buffer")
        idx = torch.randint(self.size, (batch_size,), device=self.device)
        return Batch(
            obs=self.obs[idx], context=index_context(self.context, idx),
            sample=self.sample[idx], action=self.action[idx], reward=self.reward[idx],
            next_obs=self.next_obs[idx], next_context=index_context(self.next_context, idx),
            terminated=self.terminated[idx],
        )

    # ------------------------------------------------------------------ checkpoints
    def state_dict(self) -> dict[str, Any]:
        """The held transitions (only the ``size`` written ones) and the ring position."""
        held = slice(0, self.size)
        return {
            "pos": self.pos, "size": self.size, "has_context": self._has_context,
            **{key: getattr(self, key)[held].clone() for key in (
                "obs", "next_obs", "sample", "action", "reward", "terminated")},
            "context": index_context(self.context, held),
            "next_context": index_context(self.next_context, held),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore a :meth:`state_dict` (``ValueError`` when it exceeds the capacity)."""
        size = int(state["size"])
        if size > self.capacity:
            raise ValueError(f"the stored buffer holds {size} transitions, "
                             f"more than the capacity {self.capacity}")
        self.pos, self.size = int(state["pos"]) % self.capacity, size
        self._has_context = state["has_context"]
        for key in ("obs", "next_obs", "sample", "action", "reward", "terminated"):
            store = getattr(self, key)
            store.zero_()
            store[:size] = state[key].to(self.device, store.dtype)
        for key in ("context", "next_context"):
            stored = state[key]
            full = self._alloc(stored)
            if full is not None:
                if isinstance(full, Tensor):
                    full[:size] = stored.to(self.device)
                else:
                    for name, value in full.items():
                        value[:size] = stored[name].to(self.device)
            setattr(self, key, full)


__all__ = ["Batch", "ReplayBuffer"]
