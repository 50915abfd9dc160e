"""The job of ``examples/dqct.py``: validate, (re)train or load, evaluate, write the run folder.

Callable in-process (``blct.experiments.compare`` trains missing checkpoints through it), so
neither the
library nor an installed copy ever needs the repository's ``examples/`` folder. The Hydra
configuration it is given lives in the package (``blct/conf``); :func:`compose` builds one
without a command line.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any, cast

import yaml

from blct.experiments.run_config import ConfigError, overridden_keys, resume_config, validate
from blct.experiments.train import (
    CheckpointError,
    build_lower,
    evaluation_ppo,
    json_safe,
    load_checkpoint,
    run_evaluation,
    sim_params,
    train,
)

CONFIG_MODULE = "blct.conf"


def compose(overrides: Sequence[str] = ()) -> dict[str, Any]:
    """The resolved ``dqct`` configuration for Hydra-style ``overrides`` (no run folder)."""
    from hydra import compose as hydra_compose
    from hydra import initialize_config_module
    from omegaconf import OmegaConf

    with initialize_config_module(CONFIG_MODULE, version_base=None):
        cfg = hydra_compose("dqct", overrides=list(legacy_overrides(overrides)))
    plain = cast(dict[str, Any], OmegaConf.to_container(cfg, resolve=True))  # a mapping config
    plain.pop("hydra", None)
    return plain


#: The plain tracking model's keys (lag and white noise, docs/design.md §7).
TRACKING_KEYS = ("sim.tracking_tau", "sim.tracking_noise")


def legacy_overrides(overrides: Sequence[str]) -> list[str]:
    """Command-line forms documented before today's defaults, with their old meaning.

    * ``+sim.x=v`` (the form while ``sim`` was an empty node) becomes ``++sim.x=v``: every
      ``sim`` key now exists, where a plain ``+`` would be refused by Hydra.
    * ``sim.tracking_tau`` / ``sim.tracking_noise`` set without a ``locomotion=`` choice
      select the plain tracking model *instead of* the default training world (the
      ``go1`` preset), i.e. ``locomotion=ideal`` is added; with an explicit
      ``locomotion=`` both models are asked for, which the simulator refuses.
    """
    out = ["+" + o if o.startswith("+sim.") else o for o in overrides]
    keys = [o.lstrip("+").partition("=")[0] for o in out]
    if any(k in TRACKING_KEYS for k in keys) and not any(
            k == "locomotion" or k.startswith("locomotion.") for k in keys):
        out.append("locomotion=ideal")
    return out


def resume_folder(resume: str | Path) -> Path:
    """The run folder a ``resume=`` value names (the folder, or a checkpoint inside it)."""
    path = Path(resume)
    folder = path.parent.parent if path.suffix == ".pt" else path
    if not folder.is_dir():
        raise CheckpointError(f"resume={resume}: no such run folder")
    last = folder / "checkpoints" / "last.pt"
    if not (folder / "config.yaml").is_file() and not last.is_file():
        raise CheckpointError(f"resume={resume}: {folder} holds neither config.yaml nor "
                              "checkpoints/last.pt (not a run folder)")
    return folder


def stored_config(folder: Path) -> dict[str, Any]:
    """A run's stored configuration: its ``config.yaml``, else its last checkpoint's."""
    if (folder / "config.yaml").is_file():
        try:
            cfg = yaml.safe_load((folder / "config.yaml").read_text())
        except yaml.YAMLError as exc:
            raise CheckpointError(f"{folder / 'config.yaml'} is not readable: {exc}") from exc
        if isinstance(cfg, dict):
            return cfg
    return load_checkpoint(folder / "checkpoints" / "last.pt")["config"]


def prepare(cfg: dict[str, Any], overrides: Sequence[str] = (),
            run_dir: Path | None = None) -> tuple[dict[str, Any], Path | None]:
    """The validated configuration and run folder of a job (nothing written yet).

    With ``resume`` the run folder is the resumed one and the configuration its stored one,
    changed only as :func:`blct.experiments.run_config.resume_config` allows.
    """
    if cfg.get("resume"):
        run_dir = resume_folder(cfg["resume"])
        cfg = resume_config(stored_config(run_dir), cfg, overridden_keys(overrides),
                            force=bool(cfg.get("resume_force", False)))
        if cfg.get("mode", "train") != "train":
            raise ConfigError("resume= continues training; use mode=eval checkpoint=... "
                              "to evaluate a run")
    validate(cfg)
    try:
        build_lower(cfg["lower"], sim_params(cfg))  # lower=nls without theseus: ImportError
    except ImportError as exc:
        raise ConfigError(str(exc)) from exc
    if cfg.get("mode") == "eval" and not cfg.get("checkpoint"):
        raise ConfigError("mode=eval needs checkpoint=<path to a .pt file or a run folder>")
    return cfg, run_dir


def write_config(run_dir: Path, cfg: dict[str, Any]) -> None:
    run_dir.mkdir(parents=True, exist_ok=True)
    tmp = run_dir / "config.yaml.tmp"
    tmp.write_text(yaml.safe_dump(cfg, sort_keys=False))
    tmp.replace(run_dir / "config.yaml")


def run_job(cfg: dict[str, Any], run_dir: Path, overrides: Sequence[str] = ()) -> dict[str, Any]:
    """Validate ``cfg``, then train (or resume, or load for ``mode=eval``) and evaluate.

    Raises :class:`~blct.experiments.run_config.ConfigError` for a bad value and
    :class:`~blct.experiments.train.CheckpointError` for an unusable checkpoint, both before
    anything is
    written. Returns ``{"run_dir": ..., "eval": summary or None}``.
    """
    cfg, resumed_dir = prepare(cfg, overrides, run_dir)
    run_dir = resumed_dir or run_dir
    if cfg.get("mode") == "eval":
        ppo = evaluation_ppo(cfg, load_checkpoint(cfg["checkpoint"]))
        write_config(run_dir, cfg)
    else:
        last = run_dir / "checkpoints" / "last.pt"
        if cfg.get("resume") and last.is_file():
            load_checkpoint(last)  # unreadable: fail before config.yaml is touched
        write_config(run_dir, cfg)
        ppo = train(cfg, run_dir)
        best = run_dir / "checkpoints" / "best.pt"
        if best.exists():
            ppo = evaluation_ppo(cfg, load_checkpoint(best))
    summary = run_evaluation(ppo, cfg, run_dir) if cfg["eval"].get("enabled", True) else None
    return {"run_dir": str(run_dir), "eval": summary}


def format_summary(summary: dict[str, Any]) -> str:
    """The evaluation summary as printed by the command (strict JSON, the headline figures
    of every world and split, no per-instance or per-seed lists)."""
    from blct.experiments.robustness import headline

    shown = {k: v for k, v in summary.items() if k not in ("per_instance", "robustness")}
    rob = summary.get("robustness") or {}
    if rob:
        shown["robustness"] = {sp: {w: headline(r) for w, r in worlds.items()}
                               for sp, worlds in rob.items()}
    return json.dumps(json_safe(shown), indent=2, allow_nan=False)
