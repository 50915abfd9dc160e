"""Training and evaluation behind ``examples/dqct.py`` (wired by :mod:`blct.experiments.job`).

A run folder holds the resolved ``config.yaml``, TensorBoard events, ``metrics.csv`` (one
row per PPO iteration: learning statistics only, so the same seed and thread count give
the same bytes), ``timing.csv`` (wall time and throughput per iteration), ``checkpoints/``
(``last.pt`` periodically, ``best.pt`` at the best validation success), the final
``eval.json`` (outcomes, deterministic), ``timing.json`` (planning time), and
``learning_curve.png`` / ``episode.gif``.

Reproducibility: :func:`seed_everything` runs before anything random is built (the
policy's initial weights included). Resume (:func:`train` with ``cfg.resume``) restores
the checkpoint's generators and simulator state, truncates ``metrics.csv`` /
``timing.csv`` to the checkpoint's iteration, continues the wall clock, and purges the
TensorBoard steps after it, so an interrupted run ends with the record of an
uninterrupted one.

This module is the training loop and its record; a run's objects are built by
:mod:`~blct.experiments.build`, checkpoints read and written by :mod:`~blct.checkpoint`,
the final evaluation is :mod:`~blct.experiments.run_eval`.
"""

from __future__ import annotations

import csv
import logging
import math
import time
from pathlib import Path

import torch
from tqdm import tqdm

from bilevel.rl.ppo import PPO
from blct.checkpoint import load_checkpoint, restore, save_checkpoint
from blct.experiments.build import (
    build_policy,
    make_training_sim,
    ppo_config,
    seed_everything,
    validation_set,
)
from blct.experiments.evaluate import evaluate, policy_controller
from blct.lower.modes import lower_context
from blct.run_config import RunConfig

__all__ = ["TIMING_KEYS", "train", "read_metrics", "write_metrics", "plot_learning_curve"]

log = logging.getLogger(__name__)

#: Per-iteration statistics that measure the machine, not the learning: kept out of
#: ``metrics.csv`` (so it is reproducible byte for byte) and written to ``timing.csv``.
TIMING_KEYS = ("fps", "time/collect", "time/update", "wall_time_s")


def train(cfg: RunConfig, run_dir: Path) -> PPO:
    """Train (or resume) per ``cfg``; returns the PPO object holding the last policy.

    With ``cfg.resume`` it continues from the run folder's ``checkpoints/last.pt``
    (from scratch in that folder when none was written yet); the record is truncated to
    the iteration it continues from.
    """
    torch.set_num_threads(cfg.threads)
    seed_everything(cfg.seed)
    sim = make_training_sim(cfg)
    ppo = PPO(build_policy(cfg, sim), sim, ppo_config(cfg))
    ckpt_dir = run_dir / "checkpoints"
    best = (-math.inf, -math.inf)
    wall_before = 0.0
    resumed = bool(cfg.resume) and (ckpt_dir / "last.pt").is_file()
    if resumed:
        blob = load_checkpoint(ckpt_dir / "last.pt")
        restore(ppo, blob, cfg)
        best = tuple(blob.get("best_key", best))
        wall_before = float(blob.get("wall_time_s", 0.0))
        log.info("resuming from checkpoints/last.pt at step %d", ppo.global_step)
    total = cfg.train.total_steps
    ppo.total_steps = total
    validation = validation_set(cfg)
    every = cfg.train.eval_every
    metrics_path, timing_path = run_dir / "metrics.csv", run_dir / "timing.csv"
    done = ppo.iteration  # rows after the checkpoint belong to work that is redone
    history = [r for r in read_metrics(metrics_path) if r.get("iteration", 0) <= done]
    timing = [r for r in read_metrics(timing_path) if r.get("iteration", 0) <= done]
    if not cfg.resume:
        history, timing = [], []
    writer = _tensorboard(run_dir, purge_step=ppo.global_step if cfg.resume else None)
    bar = tqdm(total=total, initial=min(ppo.global_step, total), unit="step",
               desc=f"train {cfg.scenario.name}", dynamic_ncols=True)
    smoothed = history[-1].get("episode/success_smoothed", math.nan) if history else math.nan
    start = time.perf_counter() - wall_before

    def checkpoint(name: str) -> None:
        save_checkpoint(ckpt_dir / name, ppo, cfg.to_dict(),
                        {"best_key": list(best), "wall_time_s": time.perf_counter() - start})

    while ppo.global_step < total:
        stats = ppo.iterate()
        stats["wall_time_s"] = time.perf_counter() - start
        success = stats.get("episode/success", float("nan"))
        if not math.isnan(success):
            smoothed = success if math.isnan(smoothed) else 0.7 * smoothed + 0.3 * success
        stats["episode/success_smoothed"] = smoothed
        last = ppo.global_step >= total
        if ppo.iteration % every == 0 or last:
            # Held-out validation maps (a training-generator stream, not the test set)
            # choose the best checkpoint: training success is too noisy for that.
            val = evaluate(policy_controller(ppo), cfg.scenario.name, sim.params,
                           instances=validation, device=cfg.device,
                           context=lower_context(cfg.lower)).summary()
            stats["val/success_rate"] = val["success_rate"]
            stats["val/execution_time_s"] = val["execution_time_s"]
            key = (val["success_rate"], -val["execution_time_s"]
                   if not math.isnan(val["execution_time_s"]) else -math.inf)
            if key > best:
                best = key
                checkpoint("best.pt")
            log.info("iteration %d, %d steps: training success %s, validation %.2f "
                     "(best %.2f), %.0f steps/s", ppo.iteration, ppo.global_step,
                     "n/a" if math.isnan(smoothed) else f"{smoothed:.2f}",
                     val["success_rate"], best[0], stats.get("fps", math.nan))
        row = {k: v for k, v in stats.items() if isinstance(v, int | float)}
        history.append({k: v for k, v in row.items() if k not in TIMING_KEYS})
        timing.append({"iteration": row["iteration"], "steps": row["steps"],
                       **{k: row[k] for k in TIMING_KEYS if k in row}})
        write_metrics(metrics_path, history)
        write_metrics(timing_path, timing)
        if writer is not None:
            for k, v in row.items():
                writer.add_scalar(k, v, ppo.global_step)
        bar.update(min(ppo.global_step, total) - bar.n)
        bar.set_postfix(sps=f"{stats.get('fps', 0):.0f}", success=f"{smoothed:.2f}",
                        val=f"{best[0]:.2f}")
        if ppo.iteration % cfg.train.checkpoint_every == 0 or last:
            checkpoint("last.pt")
    bar.close()
    if not (ckpt_dir / "last.pt").is_file():
        checkpoint("last.pt")
    if writer is not None:
        writer.close()
    plot_learning_curve(metrics_path, run_dir / "learning_curve.png")
    return ppo


def read_metrics(path: Path) -> list[dict[str, float]]:
    if not path.exists():
        return []
    with path.open() as f:
        return [{k: float(v) for k, v in r.items() if v not in ("", None)}
                for r in csv.DictReader(f)]


def write_metrics(path: Path, history: list[dict[str, float]]) -> None:
    """Rewrite the CSV (columns appear as metrics first occur, e.g. the first episode)."""
    fields = sorted({k for row in history for k in row})
    tmp = path.with_suffix(".tmp")
    with tmp.open("w", newline="") as f:
        w = csv.DictWriter(f, fields)
        w.writeheader()
        w.writerows(history)
    tmp.replace(path)



def _tensorboard(run_dir: Path, purge_step: int | None = None):
    """A TensorBoard writer; on resume ``purge_step`` drops the events a killed run wrote
    after its checkpoint, so the curves have one value per step."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:  # tensorboard is a dependency, but keep training without it
        return None
    return SummaryWriter(str(run_dir / "tensorboard"), purge_step=purge_step)


def plot_learning_curve(metrics_csv: Path, out: Path) -> None:
    """Training success (smoothed) with validation success, and the episode return."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = read_metrics(metrics_csv)

    def series(key: str) -> tuple[list[float], list[float]]:
        pts = [(r["steps"] / 1e3, r[key]) for r in rows if not math.isnan(r.get(key, math.nan))]
        return [p[0] for p in pts], [p[1] for p in pts]

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.2))
    axes[0].plot(*series("episode/success_smoothed"), label="training (smoothed)")
    axes[0].plot(*series("val/success_rate"), "o-", label="validation maps")
    axes[0].set_ylabel("success rate")
    axes[0].set_ylim(-0.02, 1.02)
    axes[0].legend(fontsize=8)
    axes[1].plot(*series("episode/return"))
    axes[1].set_ylabel("episode return")
    for ax in axes:
        ax.set_xlabel("environment steps (thousands)")
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)

