"""Training checkpoints on disk: versioned, written atomically, validated on load, and
restored into a policy only when its architecture and lower-level mode match. Below both
the training run (:mod:`blct.experiments`, which writes them) and the onboard controller
(:mod:`blct.controller`, which reads them without the training stack)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from bilevel.rl.ppo import PPO
from blct.lower.modes import policy_gradient

__all__ = ["CHECKPOINT_VERSION", "CheckpointError", "save_checkpoint", "load_checkpoint",
           "check_checkpoint", "restore"]

CHECKPOINT_VERSION = 1


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be loaded or does not match the configuration."""



def save_checkpoint(path: Path, ppo: PPO, cfg: dict[str, Any], extra: dict[str, Any]) -> None:
    """Write ``ppo``'s state with the run's plain config dict (``RunConfig.to_dict()``)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    blob = {"version": CHECKPOINT_VERSION, "config": cfg, "ppo": ppo.state_dict(), **extra}
    tmp = path.with_suffix(".tmp")
    torch.save(blob, tmp)
    tmp.replace(path)  # atomic: an interrupted save never leaves a corrupt checkpoint


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    path = Path(path)
    if path.is_dir():
        path = path / "checkpoints" / "last.pt"
    if not path.is_file():
        raise CheckpointError(f"checkpoint not found: {path}")
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unpickling failure
        raise CheckpointError(f"cannot read checkpoint {path}: {exc}") from exc
    if not isinstance(blob, dict) or blob.get("version") != CHECKPOINT_VERSION:
        raise CheckpointError(f"{path} is not a BLCT checkpoint (version {CHECKPOINT_VERSION})")
    check_checkpoint(blob, path)
    return blob


def check_checkpoint(blob: dict[str, Any], path: str | Path = "checkpoint") -> None:
    """Raise :class:`CheckpointError` unless ``blob`` has what loading reads, every tensor
    a resume loads finite and its variances ≥ 0 (the path of the first bad one named)."""
    cfg, ppo = blob.get("config"), blob.get("ppo")
    missing = [k for k in ("lower", "train") if not isinstance(cfg, dict) or k not in cfg]
    if not isinstance(ppo, dict):
        missing.append("ppo")
    else:
        missing += [f"ppo.{k}" for k in ("policy", "global_step", "iteration") if k not in ppo]
    if missing or not isinstance(ppo, dict):
        raise CheckpointError(f"{path} lacks {missing}: written by another version of blct, "
                              "or not a training checkpoint")
    for where, t in _tensors(ppo):
        if not t.is_floating_point():  # RNG states (bytes), instance indices, step counts
            continue
        if not bool(torch.isfinite(t).all()):
            raise CheckpointError(f"{path} has non-finite values in {where} "
                                  "(a diverged run?); use an earlier checkpoint")
        if where.rsplit(".", 1)[-1] in _SECOND_MOMENTS and bool((t < 0).any()):
            raise CheckpointError(f"{path} has negative values in {where} (a variance; "
                                  "a corrupted file?); use an earlier checkpoint")


#: Entries that are variances (their square root is taken): Adam's second moment, the
#: running variances of the observation and return normalisers.
_SECOND_MOMENTS = ("exp_avg_sq", "var")


def _tensors(tree: Any, where: str = "") -> list[tuple[str, torch.Tensor]]:
    """Every tensor of a checkpoint's ``ppo`` state with its dotted path (policy,
    optimizer state, normalisers, RNG and environment state, next observation and
    context): whatever a resume loads, so a value that would break it is refused here,
    before the run folder is touched, and not in the first update."""
    if isinstance(tree, torch.Tensor):
        return [(where, tree)]
    if isinstance(tree, dict):
        items: Any = tree.items()
    elif isinstance(tree, list | tuple):
        items = enumerate(tree)
    else:
        return []
    return [found for key, value in items
            for found in _tensors(value, f"{where}.{key}" if where else str(key))]


def restore(ppo: PPO, blob: dict[str, Any], cfg: Any) -> None:
    """Load a checkpoint into ``ppo`` built for run config ``cfg`` (a
    ``blct.run_config.RunConfig``); mismatched architecture gives a clear
    error."""
    saved = blob["config"]
    if list(saved["train"]["hidden"]) != list(cfg.train.hidden):
        raise CheckpointError(f"checkpoint has train.hidden={saved['train']['hidden']}, "
                              f"config asks for {list(cfg.train.hidden)}")
    if policy_gradient(saved["lower"]) != policy_gradient(cfg.lower):
        raise CheckpointError(
            f"checkpoint was trained with lower mode {policy_gradient(saved['lower'])!r}, "
            f"config asks for {policy_gradient(cfg.lower)!r}"
        )
    try:
        ppo.load_state_dict(blob["ppo"])
    except (KeyError, RuntimeError, ValueError) as exc:
        raise CheckpointError(f"checkpoint does not match the policy: {exc}") from exc

