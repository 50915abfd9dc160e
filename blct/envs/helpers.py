"""What both gym environments share: the recording simulator of the single env, the
render rate, action and seed checks."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import Tensor

from blct.sim.simulator import DQCTSim


class _RecordingSim(DQCTSim):
    """A DQCTSim that keeps each environment's terminal state before its autoreset and can
    force the instance of the next reset (both only used by :class:`DQCTEnv`)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.forced_instance: int | None = None
        self.final_state = self.state.clone()
        self.final_index = self.index.clone()

    def _draw(self, envs: Tensor) -> Tensor:
        if self.forced_instance is None:
            return super()._draw(envs)
        return torch.full_like(envs, self.forced_instance)

    def _reset_envs(self, envs: Tensor) -> None:
        if envs.numel() > 0:
            self.final_state = self.state.clone()
            self.final_index = self.index.clone()
        super()._reset_envs(envs)


def _fps(dt: float) -> int | float:
    fps = 1.0 / dt
    return int(round(fps)) if abs(fps - round(fps)) < 1e-9 and round(fps) > 0 else fps


def _check_actions(actions: Any, shape: tuple[int, ...], scale: Tensor) -> np.ndarray:
    """The action as float64, of ``shape``, finite, and small enough that the command it
    asks for (``action · scale``, the velocity limits) is finite in the simulator's dtype
    (``scale``'s): a finite 1e39 was inf in float32 and failed deep in the lower level."""
    try:
        a = np.asarray(actions, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise ValueError(f"action must be a numeric array of shape {shape}: {e}") from e
    if a.shape != shape:
        raise ValueError(f"action must have shape {shape}, got {a.shape}")
    shown = a.tolist() if a.size <= 10 else "..."
    if not np.isfinite(a).all():
        raise ValueError(f"action contains NaN or inf: {shown}")
    limit = torch.finfo(scale.dtype).max / max(1.0, float(scale.abs().max()))  # cast, scaled
    if not (np.abs(a) <= limit).all():
        raise ValueError(f"action entries must lie within ±{limit:.3g} (the normalised action "
                         f"times the velocity limits must fit the simulator's {scale.dtype}); "
                         f"got {shown}")
    return a


def _seed_int(seed: int | list[int] | tuple[int, ...] | None) -> int | None:
    if seed is None or isinstance(seed, (int, np.integer)):
        return None if seed is None else int(seed)
    words = [int(s) for s in seed]  # a list seeds the whole batch (one simulator)
    return int(np.random.SeedSequence(words).generate_state(1, np.uint64)[0])
