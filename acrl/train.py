"""Train and evaluate one action-constrained run (behind ``examples/acrl.py``).

A run folder holds ``config.yaml``, ``metrics.csv`` (learning statistics per PPO
iteration, projection share and distance included; no wall times, so the same seed gives
the same bytes), ``timing.csv`` (steps/s and µs per projection call per iteration),
``evals.csv`` (the deterministic evaluation every ``eval.every`` steps, as Kasaura et al.:
return, length, executed violations), ``eval.json`` (the final evaluation per episode),
``projection.json`` (µs per projection against a per-action cvxpy solve, measured here on
the final policy's own samples), ``learning_curve.png`` and ``checkpoints/last.pt``.

Modes: ``none`` (plain PPO; the adapter clips to the box, violations are counted),
``detached`` (the projection is part of the environment: PPO + projection, the published
PPO baseline of Lin et al.), ``straight_through``, ``implicit`` and ``implicit_penalty``
(implicit + ``projection_coef``·‖z*(μ) − μ‖²).

Upper levels (``algo``): ``ppo`` (:class:`~bilevel.rl.ppo.PPO`, the ``train`` settings)
or ``sac`` (:class:`~bilevel.rl.sac.SAC`, the ``sac`` settings and ``sac_hidden``: the
off-policy learner whose actor gradient crosses the projection, so that the gradient modes
can differ; every mode but ``implicit_penalty``). With ``sac`` a ``metrics.csv`` row
averages the iterations of ``log_every`` environment steps.
"""

from __future__ import annotations

import csv
import json
import math
import random
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
import yaml
from torch import Tensor
from tqdm import tqdm

from bilevel import BallLayer, BilevelPolicy, GymVectorAdapter, QPLayer
from bilevel.rl.config import PPOConfig
from bilevel.rl.ppo import PPO
from bilevel.rl.sac import SAC, window_mean
from bilevel.rl.sac_config import SACConfig
from bilevel.rl.sac_policy import BilevelActor

from .monitor import ConstraintMonitor
from .reference import compare
from .tasks import Task, make_task

MODES = ("none", "detached", "straight_through", "implicit", "implicit_penalty")
ALGOS = ("ppo", "sac")
Learner = PPO | SAC
TIMING_KEYS = ("fps", "time/collect", "time/update", "wall_time_s",
               *PPO.PROJECTION_TIMING_KEYS)


def policy_gradient(mode: str) -> str:
    if mode not in MODES:
        raise ValueError(f"unknown mode {mode!r}; choose one of {MODES}")
    return "implicit" if mode == "implicit_penalty" else mode


def algo_of(cfg: dict[str, Any]) -> str:
    """The upper level of a configuration (``ppo`` for a run folder older than ``algo``)."""
    algo = cfg.get("algo", "ppo")
    if algo not in ALGOS:
        raise ValueError(f"unknown algo {algo!r}; choose one of {ALGOS}")
    if algo == "sac" and cfg["mode"] == "implicit_penalty":
        raise ValueError("algo 'sac' has no projection penalty: mode 'implicit_penalty' is "
                         "PPO's; use mode=implicit")
    return algo


def make_task_from(cfg: dict[str, Any]) -> Task:
    options = {k: v for k, v in cfg["task"].items() if k != "name"}
    return make_task(cfg["task"]["name"], **options)


def make_env(task: Task, num_envs: int, mode: str) -> ConstraintMonitor:
    """The task's gymnasium env with the context hook; clipped to the box only in ``none``
    (in the projection modes the lower level holds the box, and nothing is clipped after)."""
    adapter = GymVectorAdapter.make(task.env_id, num_envs, context_fn=task.context,
                                    clip_actions=(mode == "none"))
    return ConstraintMonitor(adapter, task.violation)


def make_layer(task: Task, mode: str) -> Any:
    gradient = "implicit" if policy_gradient(mode) == "implicit" else "detached"
    return BallLayer(gradient) if task.layer_kind == "ball" else QPLayer("native", gradient)


def build(cfg: dict[str, Any]) -> tuple[Task, Learner, ConstraintMonitor]:
    """Task, learner (PPO or SAC: policy + training env) and evaluation env of a
    configuration."""
    mode = cfg["mode"]
    pmode = policy_gradient(mode)
    task = make_task_from(cfg)
    env = make_env(task, int(cfg["num_envs"]), mode)
    eval_env = make_env(task, int(cfg["eval"]["episodes"]), mode)
    if algo_of(cfg) == "sac":
        actor = BilevelActor(
            env.obs_dim, env.act_dim, None if pmode == "none" else task.lower,
            gradient=pmode, layer=make_layer(task, mode), hidden=tuple(cfg["sac_hidden"]),
            action_scale=env.env.action_high, aux_dim=task.aux_dim,
        )
        sac = SAC(actor, env, SACConfig(**cfg["sac"], seed=int(cfg["seed"])),
                  projection_metrics=True)
        return task, sac, eval_env
    policy = BilevelPolicy(
        env.obs_dim, env.act_dim, None if pmode == "none" else task.lower, gradient=pmode,
        layer=make_layer(task, mode), hidden=tuple(cfg["hidden"]),
        init_log_std=float(cfg["init_log_std"]), aux_dim=task.aux_dim,
    )
    coef = float(cfg["projection_coef"]) if mode == "implicit_penalty" else 0.0
    config = PPOConfig(**cfg["train"], seed=int(cfg["seed"]), projection_coef=coef)
    ppo = PPO(policy, env, config, projection_metrics=True)
    return task, ppo, eval_env


def evaluate(ppo: Learner, env: ConstraintMonitor, episodes: int, seed: int) -> dict[str, Any]:
    """Deterministic episodes (one per env copy), per-episode figures (PPO or SAC)."""
    per_env = math.ceil(episodes / env.num_envs)
    obs, context = env.reset(seed=seed)
    done_count = torch.zeros(env.num_envs, dtype=torch.long)
    rows: list[dict[str, float]] = []
    (ppo.policy if isinstance(ppo, PPO) else ppo.actor).eval()
    while bool((done_count < per_env).any()):
        action = ppo.predict(obs, context, deterministic=True)
        obs, _, terminated, truncated, context, info = env.step(action)
        done = (terminated | truncated).cpu()
        for i in torch.nonzero(done & (done_count < per_env)).flatten().tolist():
            rows.append({k: float(v[i]) for k, v in info["episode_metrics"].items()})
        done_count += done.long()
    steps = sum(r["length"] for r in rows)
    return {
        "return": float(np.mean([r["return"] for r in rows])),
        "length": float(np.mean([r["length"] for r in rows])),
        "violations": float(sum(r["violations"] for r in rows)),
        "violation_rate": float(sum(r["violations"] for r in rows) / max(steps, 1)),
        "max_excess": float(max(r["excess"] for r in rows)),
        "clipped_rate": float(sum(r["clipped"] for r in rows) / max(steps, 1)),
        "episodes": rows,
    }


@torch.no_grad()
def projection_samples(ppo: Learner, env: ConstraintMonitor, steps: int, seed: int
                       ) -> tuple[Tensor, Tensor | None]:
    """(sample, context) pairs of the policy's stochastic actions on fresh episodes."""
    obs, context = env.reset(seed=seed)
    ys, cs = [], []
    for _ in range(math.ceil(steps / env.num_envs)):
        step = (ppo.policy.act(ppo.normalize_obs(obs), context) if isinstance(ppo, PPO)
                else ppo.actor.act(obs.to(ppo.dtype), context))
        ys.append(step.sample.to(torch.float64))
        if context is not None:
            cs.append(context)
        obs, _, _, _, context, _ = env.step(step.action)
    return torch.cat(ys)[:steps], (torch.cat(cs)[:steps] if cs else None)



def _write_csv(path: Path, rows: list[dict[str, float]]) -> None:
    keys: list[str] = []
    for row in rows:
        keys += [k for k in row if k not in keys]
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=keys)
        writer.writeheader()
        for row in rows:
            writer.writerow({k: row.get(k, "") for k in keys})


def _plot(evals: list[dict[str, float]], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.2))
    ax.plot([e["step"] for e in evals], [e["return"] for e in evals], marker="o")
    ax.set_xlabel("environment steps")
    ax.set_ylabel("deterministic return")
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


# The integer settings and their smallest valid value (a key path into the configuration).
INTEGER_SETTINGS = (("total_steps", 1), ("num_envs", 1), ("threads", 1), ("seed", 0),
                    ("eval.every", 1), ("eval.episodes", 1), ("eval.seed", 0),
                    ("eval.bench_actions", 0), ("log_every", 1))


def check_config(cfg: dict[str, Any]) -> None:
    """Raise a ValueError naming the first setting outside its valid range (the message
    says the range), before :func:`run` writes anything.

    Why here and not where each is read: ``total_steps=0`` trained nothing and reported
    "steps 0" with exit 0, ``eval.every=0`` divided by zero and ``num_envs=0`` indexed an
    empty batch, each after ``config.yaml`` was written. The mode, the task's options
    and the PPO settings are checked by building them (their own messages).
    """
    for key, low in INTEGER_SETTINGS:
        value: Any = cfg
        for part in key.split("."):
            value = value[part]
        if isinstance(value, bool) or not isinstance(value, int) or value < low:
            raise ValueError(f"{key} must be an integer ≥ {low}, got {value!r}")
    for key in ("hidden", "sac_hidden"):
        hidden = cfg[key]
        if not isinstance(hidden, list | tuple) or not hidden or not all(
                isinstance(h, int) and not isinstance(h, bool) and h >= 1 for h in hidden):
            raise ValueError(f"{key} must be a non-empty list of integers ≥ 1, got {hidden!r}")
    for key, low in (("projection_coef", 0.0), ("init_log_std", -math.inf)):
        value = cfg[key]
        if isinstance(value, bool) or not isinstance(value, int | float) or not (
                math.isfinite(value) and value >= low):
            where = "a finite number" + ("" if low == -math.inf else f" ≥ {low:g}")
            raise ValueError(f"{key} must be {where}, got {value!r}")
    policy_gradient(cfg["mode"])
    algo_of(cfg)
    make_task_from(cfg)
    for key, kind in (("train", PPOConfig), ("sac", SACConfig)):  # both, whichever runs
        try:
            kind(**cfg[key], seed=int(cfg["seed"]))
        except TypeError as exc:  # an unknown key, or a value of the wrong type
            raise ValueError(f"{key}: {exc}") from exc


def _sac_window(sac: SAC, cfg: dict[str, Any], total: int) -> dict[str, float]:
    """SAC iterations up to the next multiple of ``log_every`` steps (or ``total``),
    averaged into one row (:func:`bilevel.rl.sac.window_mean`)."""
    every = int(cfg["log_every"])
    start = float(sac.global_step)
    stop = min((sac.global_step // every + 1) * every, total)
    rows = []
    while sac.global_step < stop:
        rows.append(sac.iterate())
    return window_mean(rows, start)


def run(cfg: dict[str, Any], run_dir: Path) -> dict[str, Any]:
    """Train ``cfg`` into ``run_dir`` and evaluate; returns the final summary. The
    configuration is checked first (:func:`check_config`): a bad one writes nothing."""
    check_config(cfg)
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(int(cfg["threads"]))
    seed = int(cfg["seed"])
    random.seed(seed)
    np.random.seed(seed % 2**32)  # noqa: NPY002 - third-party code may draw from it
    torch.manual_seed(seed)
    (run_dir / "config.yaml").write_text(yaml.safe_dump(cfg, sort_keys=False))
    task, ppo, eval_env = build(cfg)
    algo = algo_of(cfg)
    total, every = int(cfg["total_steps"]), int(cfg["eval"]["every"])
    episodes, eval_seed = int(cfg["eval"]["episodes"]), int(cfg["eval"]["seed"])
    ppo.total_steps = total
    metrics, timing, evals = [], [], []
    next_eval, start = every, time.perf_counter()
    name = cfg["mode"] if algo == "ppo" else f"{algo}/{cfg['mode']}"
    bar = tqdm(total=total, unit="step", desc=f"{task.name}/{name}/s{seed}",
               mininterval=5.0, disable=not cfg.get("progress", True))
    while ppo.global_step < total:
        stats = ppo.iterate() if isinstance(ppo, PPO) else _sac_window(ppo, cfg, total)
        stats["wall_time_s"] = time.perf_counter() - start
        metrics.append({k: v for k, v in stats.items() if k not in TIMING_KEYS})
        timing.append({"iteration": stats["iteration"], "steps": stats["steps"],
                       **{k: stats[k] for k in TIMING_KEYS if k in stats}})
        bar.update(int(stats["steps"]) - bar.n)
        if ppo.global_step >= next_eval or ppo.global_step >= total:
            result = evaluate(ppo, eval_env, episodes, eval_seed)
            evals.append({"step": float(ppo.global_step),
                          **{k: v for k, v in result.items() if k != "episodes"}})
            next_eval = (ppo.global_step // every + 1) * every
            bar.set_postfix(ret=f"{result['return']:.0f}", viol=int(result["violations"]))
    bar.close()
    _write_csv(run_dir / "metrics.csv", metrics)
    _write_csv(run_dir / "timing.csv", timing)
    _write_csv(run_dir / "evals.csv", evals)
    final = evaluate(ppo, eval_env, episodes, eval_seed)
    final["steps"] = ppo.global_step
    final["train_wall_time_s"] = time.perf_counter() - start
    (run_dir / "eval.json").write_text(json.dumps(final, indent=1))
    bench_n = int(cfg["eval"]["bench_actions"])
    if bench_n > 0:
        y, ctx = projection_samples(ppo, eval_env, bench_n, eval_seed + 1)
        layer = make_layer(task, "detached")
        bench = compare(task, layer, y, ctx, solver=str(cfg["eval"]["cvxpy_solver"]))
        train_rows = [t for t in timing if "projection/us_per_action" in t]
        if train_rows:
            bench["train_us_per_call"] = float(np.mean(
                [t["projection/us_per_call"] for t in train_rows]))
            bench["train_us_per_action"] = float(np.mean(
                [t["projection/us_per_action"] for t in train_rows]))
            bench["ratio_train_call_over_cvxpy_action"] = (
                bench["train_us_per_call"] / bench["cvxpy_us_per_action"])
        (run_dir / "projection.json").write_text(json.dumps(bench, indent=1))
    _plot(evals, run_dir / "learning_curve.png", f"{task.name} {cfg['mode']} seed {seed}")
    ckpt = run_dir / "checkpoints"
    ckpt.mkdir(exist_ok=True)
    torch.save({"config": cfg, algo: ppo.state_dict()}, ckpt / "last.pt")
    ppo.env.close()
    eval_env.close()
    return {"run_dir": str(run_dir), "return": final["return"],
            "violations": final["violations"], "steps": ppo.global_step}
