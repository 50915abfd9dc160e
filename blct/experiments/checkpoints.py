"""The learned methods' checkpoints: the ``--checkpoints`` argument, and training one
that is missing (in this process, through :func:`blct.experiments.job.run_job`)."""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

import torch

from blct.experiments.paper import MODE_OF, TRAIN_OVERRIDES

__all__ = ["default_train_steps", "existing_checkpoint", "train_overrides", "ensure_checkpoint",
           "missing_checkpoints", "parse_checkpoint_items"]

#: Where :func:`ensure_checkpoint` trains a missing checkpoint (with the default command's
#: budget, ``train.total_steps`` of ``configs/dqct/train/default.yaml``: the checkpoint a
#: table evaluates is the one ``python examples/dqct.py +scenario=<s>`` would train).
RUN_ROOT = "runs/compare"


def default_train_steps() -> int:
    """``train.total_steps`` of the default training configuration."""
    from blct.experiments.job import compose

    return int(compose(["+scenario=left"])["train"]["total_steps"])


def _print(message: str) -> None:
    print(message, flush=True)


def train_overrides(method: str, scenario: str, total_steps: int | None = None) -> list[str]:
    """The ``examples/dqct.py`` overrides that train ``method`` (``rl`` or ``blct``):
    the default command's budget unless ``total_steps`` is given."""
    if method not in TRAIN_OVERRIDES:
        raise ValueError(f"only learned methods have checkpoints, not {method!r}")
    budget = [] if total_steps is None else [f"train.total_steps={int(total_steps)}"]
    return [f"+scenario={scenario}", *TRAIN_OVERRIDES[method], *budget, "eval.gif=false",
            "threads=1"]


def existing_checkpoint(method: str, scenario: str, path: str | Path | None,
                        run_root: str | Path = RUN_ROOT) -> Path | None:
    """The checkpoint :func:`ensure_checkpoint` would use without training, if any: ``path``
    if it is a file, else the one an earlier comparison trained in ``run_root``."""
    if path is not None and Path(path).is_file():
        return Path(path)
    best = Path(run_root) / f"{scenario}-{MODE_OF[method]}" / "checkpoints" / "best.pt"
    return best if best.is_file() else None


def missing_checkpoints(methods: Sequence[str], scenarios: Sequence[str],
                        checkpoints: Mapping[str, Mapping[str, str | Path]],
                        run_root: str | Path = RUN_ROOT) -> list[tuple[str, str, Path]]:
    """``(method, scenario, run folder)`` of every learned checkpoint that
    :func:`ensure_checkpoint` would train (``checkpoints[method][scenario]`` missing and
    no earlier training in ``run_root``), in the order it would train them."""
    return [(m, s, Path(run_root) / f"{s}-{MODE_OF[m]}") for s in scenarios for m in methods
            if m in TRAIN_OVERRIDES
            and existing_checkpoint(m, s, checkpoints.get(m, {}).get(s), run_root) is None]


def ensure_checkpoint(method: str, scenario: str, path: str | Path | None,
                      train_missing: bool = True, run_root: str | Path = RUN_ROOT,
                      total_steps: int | None = None,
                      log: Callable[[str], None] | None = _print) -> Path:
    """``path`` if it exists; else train one (``<run_root>/<scenario>-<mode>``) and return
    its ``checkpoints/best.pt``. Relative paths are taken from the working directory (the
    repository root for the default checkpoints); training runs in this process through
    :func:`blct.experiments.job.run_job`, so an installed package needs no ``examples/`` folder."""
    from blct.experiments.job import compose, run_job

    found = existing_checkpoint(method, scenario, path, run_root)
    if found is not None:
        return found
    run_dir = Path(run_root) / f"{scenario}-{MODE_OF[method]}"
    best = run_dir / "checkpoints" / "best.pt"
    if not train_missing:
        raise FileNotFoundError(f"no {method} checkpoint for {scenario}: {path}")
    overrides = train_overrides(method, scenario, total_steps)
    if log is not None:
        log(f"{method}/{scenario}: checkpoint {path} missing, training into {run_dir}: "
            f"{' '.join(overrides)}")
    threads = torch.get_num_threads()
    try:
        run_job(compose(overrides), run_dir, overrides)
    finally:
        torch.set_num_threads(threads)
    if not best.is_file():
        raise FileNotFoundError(f"training did not write {best}")
    return best


def parse_checkpoint_items(items: Sequence[str]) -> dict[str, dict[str, str]]:
    """``method.scenario=path`` items, or one JSON object / JSON file of that mapping
    (the ``--checkpoints`` argument of the example scripts)."""
    items = list(items)
    if len(items) == 1 and (items[0].lstrip().startswith("{") or items[0].endswith(".json")):
        text = items[0] if items[0].lstrip().startswith("{") else Path(items[0]).read_text()
        return {m: dict(v) for m, v in json.loads(text).items()}
    out: dict[str, dict[str, str]] = {}
    for item in items:
        key, sep, path = item.partition("=")
        method, dot, scen = key.partition(".")
        if not (sep and dot and path):
            raise SystemExit(f"--checkpoints: expected method.scenario=path, got {item!r}")
        out.setdefault(method, {})[scen] = path
    return out
