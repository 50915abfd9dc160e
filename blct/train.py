"""The main job behind ``examples/dqct.py``: train BLCT with PPO, checkpoint, evaluate.

Everything reusable lives here so the Hydra script stays thin. A run folder holds the
resolved ``config.yaml``, TensorBoard events and ``metrics.csv``, ``checkpoints/``
(``last.pt`` periodically, ``best.pt`` at the best training success rate), the final
``eval.json``, ``learning_curve.png`` and ``episode.gif``.
"""

from __future__ import annotations

import csv
import json
import math
import time
from pathlib import Path
from typing import Any

import torch
from tqdm import tqdm

from bilevel import BilevelPolicy, NLSLayer, QPLayer
from bilevel.ppo import PPO, PPOConfig

from . import scenarios
from .config import SimParams
from .evaluate import EvalResult, evaluate, policy_controller
from .lower_level import DQCTLowerLevel
from .sim import DQCTSim

CHECKPOINT_VERSION = 1
LOWER_MODES = ("detached", "straight_through", "implicit")
VALIDATION_SEED = 1_000_003  # training-pool seeds are the run seeds (small integers)


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be loaded or does not match the configuration."""


def sim_params(cfg: dict[str, Any]) -> SimParams:
    return SimParams.from_dict(cfg.get("sim") or {})


def policy_mode(lower: dict[str, Any]) -> str:
    """The :class:`BilevelPolicy` mode a ``lower`` config asks for (validated)."""
    if lower["name"] == "none":
        return "none"
    gradient = lower["gradient"]
    if gradient not in LOWER_MODES:
        raise ValueError(
            f"lower.gradient={gradient!r} is not valid; choose one of {LOWER_MODES} "
            "(or lower=none for the plain-RL baseline)"
        )
    return gradient


def lower_context(lower: dict[str, Any]) -> str:
    """The simulator context (``DQCTSim(context=...)``) a ``lower`` config needs."""
    return "nls" if lower["name"] == "nls" else "qp"


def build_lower(lower: dict[str, Any], params: SimParams, device: Any = "cpu") -> tuple[Any, Any]:
    """``(builder, layer)`` of the lower level a ``lower`` config asks for.

    ``lower=qp``: :class:`DQCTLowerLevel` + :class:`bilevel.QPLayer`; ``lower=nls``:
    :class:`~blct.lower_level_nls.DQCTNLSLowerLevel` + :class:`bilevel.NLSLayer` (theseus,
    an optional extra: a clear ImportError without it), its gradient ``lower.backward``
    in mode ``implicit``.
    """
    mode = policy_mode(lower)
    if lower["name"] == "nls":
        from .lower_level_nls import DQCTNLSLowerLevel

        gradient = lower.get("backward", "implicit") if mode == "implicit" else "detached"
        layer = NLSLayer(gradient=gradient, **dict(lower.get("solver") or {}))
        return DQCTNLSLowerLevel(params, alpha=float(lower.get("alpha", 1.0)),
                                 device=device), layer
    gradient = "implicit" if mode == "implicit" else "detached"
    layer = QPLayer(lower.get("backend", "native"), gradient)
    return (None if mode == "none" else DQCTLowerLevel(params, device=device)), layer


def build_policy(cfg: dict[str, Any], sim: DQCTSim) -> BilevelPolicy:
    lower, train = cfg["lower"], cfg["train"]
    mode = policy_mode(lower)
    builder, layer = build_lower(lower, sim.params, sim.device)
    policy = BilevelPolicy(
        sim.obs_dim, sim.act_dim, builder, mode=mode,
        layer=layer,
        hidden=tuple(train["hidden"]), init_log_std=train["init_log_std"],
        action_scale=sim.action_scale.cpu(),
    )
    return policy.to(cfg.get("device", "cpu"))


def ppo_config(cfg: dict[str, Any]) -> PPOConfig:
    t = cfg["train"]
    keys = ("num_steps", "update_epochs", "num_minibatches", "learning_rate", "gamma",
            "gae_lambda", "clip_coef", "ent_coef", "vf_coef", "max_grad_norm", "norm_obs",
            "norm_reward")
    return PPOConfig(**{k: t[k] for k in keys}, seed=int(cfg["seed"]),
                     projection_coef=float(cfg["lower"].get("projection_coef", 0.0)))


def make_training_sim(cfg: dict[str, Any]) -> DQCTSim:
    scen = cfg["scenario"]
    pool = scenarios.stack(
        scenarios.training_pool(scen["name"], int(scen["pool_size"]), seed=int(cfg["seed"]))
    )
    return DQCTSim(pool, int(cfg["train"]["num_envs"]), sim_params(cfg), seed=int(cfg["seed"]),
                   device=cfg.get("device", "cpu"), context=lower_context(cfg["lower"]))


# ---------------------------------------------------------------------- checkpoints
def save_checkpoint(path: Path, ppo: PPO, cfg: dict[str, Any], extra: dict[str, Any]) -> None:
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
    return blob


def restore(ppo: PPO, blob: dict[str, Any], cfg: dict[str, Any]) -> None:
    """Load a checkpoint into ``ppo``; mismatched architecture gives a clear error."""
    saved = blob["config"]
    for key in ("hidden",):
        if list(saved["train"][key]) != list(cfg["train"][key]):
            raise CheckpointError(
                f"checkpoint has train.{key}={saved['train'][key]}, config asks for "
                f"{cfg['train'][key]}"
            )
    if policy_mode(saved["lower"]) != policy_mode(cfg["lower"]):
        raise CheckpointError(
            f"checkpoint was trained with lower mode {policy_mode(saved['lower'])!r}, "
            f"config asks for {policy_mode(cfg['lower'])!r}"
        )
    try:
        ppo.load_state_dict(blob["ppo"])
    except (KeyError, RuntimeError, ValueError) as exc:
        raise CheckpointError(f"checkpoint does not match the policy: {exc}") from exc


# ---------------------------------------------------------------------- training
def train(cfg: dict[str, Any], run_dir: Path) -> PPO:
    """Train (or resume) per ``cfg``; returns the PPO object holding the best policy."""
    torch.set_num_threads(int(cfg.get("threads", 2)))
    sim = make_training_sim(cfg)
    ppo = PPO(build_policy(cfg, sim), sim, ppo_config(cfg))
    ckpt_dir = run_dir / "checkpoints"
    best = (-math.inf, -math.inf)
    if cfg.get("resume"):
        blob = load_checkpoint(cfg["resume"])
        restore(ppo, blob, cfg)
        best = tuple(blob.get("best_key", best))
    total = int(cfg["train"]["total_steps"])
    ppo.total_steps = total
    validation = validation_set(cfg)
    every = int(cfg["train"]["eval_every"])
    metrics_path = run_dir / "metrics.csv"
    history = read_metrics(metrics_path) if cfg.get("resume") else []
    writer = _tensorboard(run_dir)
    bar = tqdm(total=total, initial=min(ppo.global_step, total), unit="step",
               desc=f"train {cfg['scenario']['name']}", dynamic_ncols=True)
    smoothed = float("nan")
    start = time.time()
    while ppo.global_step < total:
        stats = ppo.iterate()
        stats["wall_time_s"] = time.time() - start
        success = stats.get("episode/success", float("nan"))
        if not math.isnan(success):
            smoothed = success if math.isnan(smoothed) else 0.7 * smoothed + 0.3 * success
        stats["episode/success_smoothed"] = smoothed
        last = ppo.global_step >= total
        if ppo.iteration % every == 0 or last:
            # Held-out validation maps (a training-generator stream, not the test set)
            # choose the best checkpoint: training success is too noisy for that.
            val = evaluate(policy_controller(ppo), cfg["scenario"]["name"], ppo.env.params,
                           instances=validation, device=cfg.get("device", "cpu"),
                           context=lower_context(cfg["lower"])).summary()
            stats["val/success_rate"] = val["success_rate"]
            stats["val/execution_time_s"] = val["execution_time_s"]
            key = (val["success_rate"], -val["execution_time_s"]
                   if not math.isnan(val["execution_time_s"]) else -math.inf)
            if key > best:
                best = key
                save_checkpoint(ckpt_dir / "best.pt", ppo, cfg, {"best_key": list(best)})
        row = {k: v for k, v in stats.items() if isinstance(v, (int, float))}
        history.append(row)
        write_metrics(metrics_path, history)
        if writer is not None:
            for k, v in row.items():
                writer.add_scalar(k, v, ppo.global_step)
        bar.update(min(ppo.global_step, total) - bar.n)
        bar.set_postfix(sps=f"{stats.get('fps', 0):.0f}", success=f"{smoothed:.2f}",
                        val=f"{best[0]:.2f}")
        if ppo.iteration % int(cfg["train"]["checkpoint_every"]) == 0:
            save_checkpoint(ckpt_dir / "last.pt", ppo, cfg, {"best_key": list(best)})
    bar.close()
    save_checkpoint(ckpt_dir / "last.pt", ppo, cfg, {"best_key": list(best)})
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


def validation_set(cfg: dict[str, Any]) -> list[scenarios.Layout]:
    """Held-out maps for checkpoint selection: a training stream no pool ever uses."""
    n = int(cfg["train"]["val_instances"])
    return scenarios.training_pool(cfg["scenario"]["name"], n, seed=VALIDATION_SEED)


def _tensorboard(run_dir: Path):
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:  # tensorboard is a dependency, but keep training without it
        return None
    return SummaryWriter(str(run_dir / "tensorboard"))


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


# ---------------------------------------------------------------------- evaluation
def evaluation_ppo(cfg: dict[str, Any], blob: dict[str, Any]) -> PPO:
    """A PPO shell holding a checkpoint's policy and normaliser, for evaluation."""
    saved = blob["config"]
    cfg = {**cfg, "lower": saved["lower"], "train": saved["train"]}
    sim = make_eval_sim(cfg, 1)
    ppo = PPO(build_policy(cfg, sim), sim, ppo_config(cfg))
    restore(ppo, blob, cfg)
    return ppo


def make_eval_sim(cfg: dict[str, Any], n: int, context: str | None = None) -> DQCTSim:
    layouts = scenarios.test_set(cfg["scenario"]["name"])[:n]
    return DQCTSim(scenarios.stack(layouts), n, sim_params(cfg), fixed_assignment=True,
                   device=cfg.get("device", "cpu"),
                   context=context or lower_context(cfg["lower"]))


def run_evaluation(ppo: PPO, cfg: dict[str, Any], run_dir: Path) -> dict[str, Any]:
    torch.set_num_threads(1)  # planning time is defined on one thread (DESIGN §5)
    name = cfg["scenario"]["name"]
    k = (cfg.get("eval") or {}).get("instances")
    layouts = scenarios.test_set(name)[: int(k)] if k else None
    # the context the policy's lower level needs (a checkpoint's, in mode=eval)
    context = getattr(ppo.env, "context_kind", lower_context(cfg["lower"]))
    result: EvalResult = evaluate(policy_controller(ppo), name, sim_params(cfg),
                                  instances=layouts, device=cfg.get("device", "cpu"),
                                  context=context)
    summary = {"scenario": cfg["scenario"]["name"],
               "lower": policy_mode(cfg["lower"]), **result.summary()}
    summary["per_instance"] = {
        "success": result.success.tolist(),
        "collision": result.collision.tolist(),
        "execution_time_s": result.execution_time.tolist(),
        "path_length_m": result.path_length.tolist(),
        "planning_time_s": result.planning_time.tolist(),
        "solvable": result.solvable.tolist(),
    }
    (run_dir / "eval.json").write_text(json.dumps(summary, indent=2))
    if cfg.get("eval", {}).get("gif", True):
        write_test_gif(ppo, cfg, run_dir / "episode.gif", context)
    torch.set_num_threads(int(cfg.get("threads", 2)))
    return summary


def write_test_gif(ppo: PPO, cfg: dict[str, Any], path: Path, context: str | None = None) -> None:
    """Roll out the policy on test instance 0 and write the frames to a GIF."""
    from .render import write_episode_gif

    write_episode_gif(make_eval_sim(cfg, 1, context), policy_controller(ppo), path, seed=0)
