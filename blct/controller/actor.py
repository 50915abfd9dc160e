"""The deterministic actor of a checkpoint (weights as float32 numpy, no training stack)
and the reading of a checkpoint into it."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from blct.checkpoint import load_checkpoint
from blct.controller.errors import ControllerError


@dataclass
class Actor:
    """The deterministic actor of a checkpoint: ``mean = net(obs) · action_scale``."""

    weights: list[tuple[np.ndarray, np.ndarray]]  # per layer (W (out, in), b), float32
    action_scale: np.ndarray  # (5,) float32

    @property
    def sizes(self) -> list[int]:
        return [self.weights[0][0].shape[1]] + [w.shape[0] for w, _ in self.weights]

    def padded(self) -> tuple[np.ndarray, np.ndarray]:
        """``(weights (L, in, out) float32, biases (L, out) float64)``, each layer's matrix
        transposed and zero-padded to the widest layer (:func:`_mlp`; float32 as in the
        checkpoint: half the memory a decision streams through)."""
        L, wide = len(self.weights), max(self.sizes)
        W, b = np.zeros((L, wide, wide), np.float32), np.zeros((L, wide))
        for i, (w, bias) in enumerate(self.weights):
            W[i, :w.shape[1], :w.shape[0]] = w.T
            b[i, :bias.shape[0]] = bias
        return W, b

    def torch_module(self) -> torch.nn.Sequential:
        layers: list[torch.nn.Module] = []
        for i, (w, b) in enumerate(self.weights):
            lin = torch.nn.Linear(w.shape[1], w.shape[0])
            with torch.no_grad():
                lin.weight.copy_(torch.from_numpy(w))
                lin.bias.copy_(torch.from_numpy(b))
            layers.append(lin)
            if i < len(self.weights) - 1:
                layers.append(torch.nn.Tanh())
        return torch.nn.Sequential(*layers).eval()


def _checkpoint_path(path: str | Path) -> Path:
    path = Path(path)
    if path.is_dir():
        for name in ("best.pt", "last.pt"):
            if (path / "checkpoints" / name).is_file():
                return path / "checkpoints" / name
        raise ControllerError(f"{path} holds no checkpoints/best.pt or checkpoints/last.pt")
    return path


def read_checkpoint(path: str | Path) -> tuple[dict[str, Any], Actor, dict[str, Any] | None]:
    """``(config, actor, obs_rms)`` of a checkpoint (a run folder: its ``best.pt``, else
    ``last.pt``), validated by :func:`blct.checkpoint.load_checkpoint`."""
    blob = load_checkpoint(_checkpoint_path(path))
    return blob["config"], actor_from_state(blob["ppo"]["policy"], str(path)), blob["ppo"].get(
        "obs_rms")


def actor_from_state(state: Any, where: str = "the policy") -> Actor:
    """The :class:`Actor` of a :class:`bilevel.rl.policy.BilevelPolicy` state dict (weights
    copied to float32 numpy)."""
    layers = []
    i = 0
    while f"actor.{i}.weight" in state:
        layers.append((state[f"actor.{i}.weight"].float().numpy().copy(),
                       state[f"actor.{i}.bias"].float().numpy().copy()))
        i += 2  # Linear, Tanh, Linear, ...
    if not layers or f"actor.{i - 1}.weight" in state:
        raise ControllerError(f"{where}: the actor is not a Linear/activation stack")
    return Actor(layers, state["action_scale"].float().numpy().copy())
