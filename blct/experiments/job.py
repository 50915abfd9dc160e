"""The job of ``examples/dqct.py``: validate, (re)train or load, evaluate, write the run folder.

Callable in-process (``blct.experiments.compare`` trains missing checkpoints through it), so
neither the library nor an installed copy ever needs the repository's ``examples/`` folder.
The Hydra configuration is the package ``blct.conf``: the repository's ``configs/dqct``
(``blct/conf`` links there; the wheel ships the files in ``blct/conf``). :func:`compose`
builds one without a command line.

The job logs through :mod:`logging` (the ``blct`` loggers): the run folder first, a line when
the numba kernels compile (a first run), the training's progress at every validation, the
evaluation summary. The lines go to the run folder's ``dqct.log`` (Hydra's log file for
``examples/dqct.py``, or one this module opens, e.g. for a resumed run or an in-process
caller) and, under Hydra, to the console.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Iterable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any, cast

import yaml

from blct.checkpoint import CheckpointError, load_checkpoint
from blct.experiments.build import build_lower, checkpoint_run_config, evaluation_ppo
from blct.experiments.run_eval import json_safe, run_evaluation
from blct.experiments.train import train
from blct.model.kernel_cache import on_first_compile
from blct.run_config import (
    ConfigError,
    RunConfig,
    overridden_keys,
    resume_config,
)

CONFIG_MODULE = "blct.conf"
#: The job's log file in its run folder (Hydra names it after the script, examples/dqct.py).
LOG_FILE = "dqct.log"
COMPILING = "compiling the numba kernels (first run only, about a minute; cached afterwards)"
log = logging.getLogger(__name__)


def compose(overrides: Sequence[str] = ()) -> dict[str, Any]:
    """The resolved ``dqct`` configuration for Hydra-style ``overrides`` (no run folder)."""
    from hydra import compose as hydra_compose
    from hydra import initialize_config_module
    from omegaconf import OmegaConf

    with initialize_config_module(CONFIG_MODULE, version_base=None):
        cfg = hydra_compose("dqct", overrides=list(overrides))
    plain = cast(dict[str, Any], OmegaConf.to_container(cfg, resolve=True))  # a mapping config
    plain.pop("hydra", None)
    return plain


def unknown_command_line_keys(argv: Iterable[str]) -> str | None:
    """The error for the first ``key=value`` override of a command line that names no
    existing key (valid keys of its section listed), or ``None``.

    Hydra refuses such an override itself ("Could not override 'lower.gradiant'") but
    names neither the valid keys nor the section; ``examples/dqct.py`` asks this first.
    Config-group selections (``+scenario=left``, ``lower=nls``) are composed, so the
    keys of the chosen group options are the valid ones; ``+``/``~`` overrides, Hydra's
    own keys and flags are left to Hydra and :func:`validate`.
    """
    items = [a for a in argv if "=" in a and not a.startswith("-")]
    groups = ("scenario", "lower", "train", "sim", "robot", "locomotion")
    selections = [a for a in items if a.split("=", 1)[0].lstrip("+") in groups]
    try:
        cfg: Any = compose(selections)
    except Exception:  # noqa: BLE001 - a bad selection is Hydra's to report
        return None
    for item in items:
        key = item.split("=", 1)[0]
        if item in selections or key.startswith(("+", "~", "hydra")) or "/" in key:
            continue
        node, path = cfg, list[str]()
        for part in key.split("."):
            if not isinstance(node, Mapping) or part not in node:
                where = ".".join(path) or "top-level"
                valid = sorted(node) if isinstance(node, Mapping) else []
                return (f"unknown key {key!r}: {where} has no {part!r}; valid: {valid} "
                        f"(add a leading + only to append a new key)")
            node, path = node[part], [*path, part]
    return None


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


def prepare(cfg: Mapping[str, Any], overrides: Sequence[str] = (),
            run_dir: Path | None = None) -> tuple[RunConfig, Path | None]:
    """The validated, typed configuration and run folder of a job (nothing written yet).

    With ``resume`` the run folder is the resumed one and the configuration its stored one,
    changed only as :func:`blct.run_config.resume_config` allows (resume
    merges plain dicts; the typed config is built from the result).
    """
    if cfg.get("resume"):
        run_dir = resume_folder(cfg["resume"])
        cfg = resume_config(stored_config(run_dir), cfg, overridden_keys(overrides),
                            force=bool(cfg.get("resume_force", False)))
        if cfg.get("mode", "train") != "train":
            raise ConfigError("resume= continues training; use mode=eval checkpoint=... "
                              "to evaluate a run")
    typed = RunConfig.from_dict(cfg)
    try:
        build_lower(typed.lower, typed.sim)  # lower=nls without theseus: ImportError
    except ImportError as exc:
        raise ConfigError(str(exc)) from exc
    if typed.mode == "eval" and not typed.checkpoint:
        raise ConfigError("mode=eval needs checkpoint=<path to a .pt file or a run folder>")
    if typed.resume and run_dir is not None:
        _check_budget(typed, run_dir)
    return typed, run_dir


def _check_budget(cfg: RunConfig, run_dir: Path) -> None:
    """Refuse a resumed budget below the steps the run has done: training would stop at
    once and the run's record (config.yaml, eval.json) be rewritten to the smaller one."""
    last = run_dir / "checkpoints" / "last.pt"
    if not last.is_file():
        return
    done = int(load_checkpoint(last)["ppo"]["global_step"])
    if cfg.train.total_steps < done:
        raise ConfigError(f"train.total_steps={cfg.train.total_steps} is below the {done} "
                          f"steps {run_dir} has done; resume with train.total_steps >= "
                          f"{done} to train longer")


def write_config(run_dir: Path, cfg: RunConfig | Mapping[str, Any]) -> None:
    """Write ``config.yaml`` (:meth:`RunConfig.to_dict`, in its key order) atomically."""
    plain = cfg.to_dict() if isinstance(cfg, RunConfig) else dict(cfg)
    run_dir.mkdir(parents=True, exist_ok=True)
    tmp = run_dir / "config.yaml.tmp"
    tmp.write_text(yaml.safe_dump(plain, sort_keys=False))
    tmp.replace(run_dir / "config.yaml")


def run_job(cfg: Mapping[str, Any], run_dir: Path, overrides: Sequence[str] = ()
            ) -> dict[str, Any]:
    """Validate ``cfg``, then train (or resume, or load for ``mode=eval``) and evaluate.

    Raises :class:`~blct.run_config.ConfigError` for a bad value and
    :class:`~blct.checkpoint.CheckpointError` for an unusable checkpoint, both before
    anything is
    written. Returns ``{"run_dir": ..., "eval": summary or None}``.
    """
    run, resumed_dir = prepare(cfg, overrides, run_dir)
    run_dir = resumed_dir or run_dir
    blob = None
    if run.mode == "eval":
        assert run.checkpoint is not None  # prepare refuses mode=eval without one
        blob = load_checkpoint(run.checkpoint)
        run = checkpoint_run_config(run, blob["config"], overrides)
    last = run_dir / "checkpoints" / "last.pt"
    if blob is None and run.resume and last.is_file():
        load_checkpoint(last)  # unreadable: fail before config.yaml is touched
    with run_log(run_dir), on_first_compile(lambda: log.info(COMPILING)):
        log.info("run folder: %s", run_dir)
        if blob is not None:
            ppo = evaluation_ppo(run, blob)
            write_config(run_dir, run)
        else:
            write_config(run_dir, run)
            ppo = train(run, run_dir)
            best = run_dir / "checkpoints" / "best.pt"
            if best.exists():
                ppo = evaluation_ppo(run, load_checkpoint(best))
        summary = None
        if run.eval.enabled:
            summary = run_evaluation(ppo, run, run_dir)
            log.info("%s", format_summary(summary))
        log.info("run folder: %s", run_dir)
    return {"run_dir": str(run_dir), "eval": summary}


@contextmanager
def run_log(run_dir: Path) -> Iterator[None]:
    """Inside the block the ``blct`` loggers write INFO lines to ``<run_dir>/dqct.log``
    (appended; opened on the first line), unless a handler already writes that file (Hydra's
    for a fresh ``examples/dqct.py`` run), and console log lines are written above the
    training's progress bar instead of through it."""
    from tqdm.contrib.logging import logging_redirect_tqdm

    path = (run_dir / LOG_FILE).resolve()
    logger = logging.getLogger("blct")
    handlers = [*logging.getLogger().handlers, *logger.handlers]
    handler = None
    if not any(isinstance(h, logging.FileHandler) and Path(h.baseFilename).resolve() == path
               for h in handlers):
        run_dir.mkdir(parents=True, exist_ok=True)
        handler = logging.FileHandler(path, delay=True)
        handler.setFormatter(logging.Formatter(
            "[%(asctime)s][%(name)s][%(levelname)s] - %(message)s"))
        logger.addHandler(handler)
    level = logger.level
    if logger.getEffectiveLevel() > logging.INFO:
        logger.setLevel(logging.INFO)
    try:
        with logging_redirect_tqdm():
            yield
    finally:
        logger.setLevel(level)
        if handler is not None:
            logger.removeHandler(handler)
            handler.close()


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
