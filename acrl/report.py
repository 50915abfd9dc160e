"""Aggregate ACRL run folders into ``results/acrl``: per-mode tables, curves, IQM + CIs.

    python -m acrl.report runs/acrl_50k results/acrl

Reads ``<runs>/<task>/<mode>/seed<k>/`` (``examples/acrl.py`` folders), copies each run's
small records (config, metrics, timing, evaluations, projection benchmark) under
``<out>/per_run/``, and writes ``summary.json``, ``table.md`` and ``<task>_curves.png``.
Final return = the mean over the final deterministic evaluation's episodes; IQM and its
95 % percentile-bootstrap CI over seeds come from rliable (with 3 seeds the IQM is the
mean: a 25 % trim of 3 values removes none; the CI is still the bootstrap's).
"""

from __future__ import annotations

import csv
import json
import shutil
import sys
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from .train import MODES

COPY = ("config.yaml", "metrics.csv", "timing.csv", "evals.csv", "eval.json", "projection.json")


def _rows(path: Path) -> list[dict[str, float]]:
    with path.open() as f:
        return [{k: float(v) if v not in ("", None) else float("nan") for k, v in r.items()}
                for r in csv.DictReader(f)]


def load_run(folder: Path) -> dict[str, Any]:
    """The figures of one finished run folder."""
    final = json.loads((folder / "eval.json").read_text())
    evals = _rows(folder / "evals.csv")
    metrics = _rows(folder / "metrics.csv")
    timing = _rows(folder / "timing.csv")
    bench_path = folder / "projection.json"
    bench = json.loads(bench_path.read_text()) if bench_path.exists() else {}
    eval_steps = sum(e["length"] * 5 for e in evals)  # 5 episodes per evaluation
    eval_viol = sum(e["violations"] for e in evals)
    ep_len = [m["episode/length"] for m in metrics if np.isfinite(m.get("episode/length", np.nan))]
    ep_viol = [m["episode/violations"] for m in metrics
               if np.isfinite(m.get("episode/violations", np.nan))]
    unsolved = sum(m.get("projection/relaxed", 0.0) + m.get("projection/failed", 0.0)
                   for m in metrics)
    solves = sum(m.get("projection/solved", 0.0) for m in metrics)
    changed = [m["projection/changed_frac"] for m in metrics if "projection/changed_frac" in m]
    dist = [m["projection/distance_mean"] for m in metrics if "projection/distance_mean" in m]
    us_action = [t["projection/us_per_action"] for t in timing
                 if np.isfinite(t.get("projection/us_per_action", np.nan))]
    us_call = [t["projection/us_per_call"] for t in timing
               if np.isfinite(t.get("projection/us_per_call", np.nan))]
    cvx = bench.get("cvxpy_us_per_action")
    us_med = float(np.median(us_action)) if us_action else None
    return {
        "speedup_train": cvx / us_med if cvx and us_med else None,
        "speedup_batch": cvx / bench["layer_batch_us_per_action"] if cvx else None,
        "speedup_batch1": cvx / bench["layer_batch1_us_per_action"] if cvx else None,
        "final_return": final["return"],
        "best_eval_return": max(e["return"] for e in evals),
        "steps": final["steps"],
        "final_eval_violations": final["violations"],
        "eval_violations": eval_viol,
        "eval_violation_rate": eval_viol / max(eval_steps, 1),
        "train_violation_rate": (float(np.sum(ep_viol) / np.sum(ep_len)) if ep_len else None),
        "projected_share": float(np.mean(changed)) if changed else None,
        "train_solves": solves + unsolved,
        "train_unsolved": unsolved,
        "projection_distance": float(np.mean(dist)) if dist else None,
        "train_us_per_action_median": float(np.median(us_action)) if us_action else None,
        "train_us_per_call_median": float(np.median(us_call)) if us_call else None,
        "bench": bench,
        "curve": [(e["step"], e["return"]) for e in evals],
        "wall_time_s": final.get("train_wall_time_s"),
    }


def iqm_ci(values: list[float], reps: int = 2000, seed: int = 0) -> tuple[float, float, float]:
    """rliable's IQM with its 95 % percentile-bootstrap CI for one task's seeds."""
    from rliable import library as rly
    from rliable import metrics as rm

    scores = {"x": np.asarray(values, dtype=float).reshape(-1, 1)}
    np.random.seed(seed)  # noqa: NPY002 - rliable's bootstrap draws from numpy's global RNG
    point, ci = rly.get_interval_estimates(
        scores, lambda s: np.array([rm.aggregate_iqm(s)]), method="percentile", reps=reps)
    return float(point["x"][0]), float(ci["x"][0, 0]), float(ci["x"][1, 0])


def _median(xs: list[float | None]) -> float | None:
    xs = [x for x in xs if x is not None]
    return float(np.median(xs)) if xs else None


def _is_ppo(run_dir: Path) -> bool:
    """Whether a run folder is a PPO run: this report's tables are PPO's (an ``algo=sac``
    run shares the default ``runs/acrl/<task>/<mode>/`` folders)."""
    config = yaml.safe_load((run_dir / "config.yaml").read_text()) \
        if (run_dir / "config.yaml").exists() else {}
    return (config or {}).get("algo", "ppo") == "ppo"


def summarise(runs_root: Path, out: Path) -> dict[str, Any]:
    summary: dict[str, Any] = {}
    for task_dir in sorted(p for p in runs_root.iterdir() if p.is_dir()):
        task = task_dir.name
        for mode in MODES:
            seeds = sorted(p for p in (task_dir / mode).glob("seed*")
                           if (p / "eval.json").exists() and _is_ppo(p))
            if not seeds:
                continue
            runs = [load_run(p) for p in seeds]
            for p in seeds:
                dest = out / "per_run" / task / mode / p.name
                dest.mkdir(parents=True, exist_ok=True)
                for name in COPY:
                    if (p / name).exists():
                        shutil.copy2(p / name, dest / name)
            finals = [r["final_return"] for r in runs]
            iqm, lo, hi = iqm_ci(finals) if len(finals) >= 2 else (finals[0], np.nan, np.nan)
            benches = [r["bench"] for r in runs if r["bench"]]
            summary.setdefault(task, {})[mode] = {
                "seeds": len(runs), "steps": runs[0]["steps"],
                "final_return_per_seed": finals,
                "final_return_iqm": iqm, "final_return_ci95": [lo, hi],
                "best_eval_return_mean": float(np.mean([r["best_eval_return"] for r in runs])),
                "eval_violations_total": float(sum(r["eval_violations"] for r in runs)),
                "eval_violation_rate": float(np.mean([r["eval_violation_rate"] for r in runs])),
                "train_violation_rate": _median([r["train_violation_rate"] for r in runs]),
                "projected_share": _median([r["projected_share"] for r in runs]),
                "train_solves_total": float(sum(r["train_solves"] for r in runs)),
                "train_unsolved_total": float(sum(r["train_unsolved"] for r in runs)),
                "projection_distance": _median([r["projection_distance"] for r in runs]),
                "train_us_per_action": _median([r["train_us_per_action_median"] for r in runs]),
                "train_us_per_call": _median([r["train_us_per_call_median"] for r in runs]),
                "bench_batch1_us": _median([b["layer_batch1_us_per_action"] for b in benches]),
                "bench_batch_us": _median([b["layer_batch_us_per_action"] for b in benches]),
                "cvxpy_us": _median([b["cvxpy_us_per_action"] for b in benches]),
                "max_abs_diff_vs_cvxpy": max((b["max_abs_diff_vs_cvxpy"] for b in benches),
                                             default=None),
                "speedup_train_median": _median([r["speedup_train"] for r in runs]),
                "speedup_train_min": min((r["speedup_train"] for r in runs
                                          if r["speedup_train"]), default=None),
                "speedup_batch_median": _median([r["speedup_batch"] for r in runs]),
                "speedup_batch1_median": _median([r["speedup_batch1"] for r in runs]),
                "wall_time_s_mean": float(np.mean([r["wall_time_s"] for r in runs])),
                "curves": [r["curve"] for r in runs],
            }
        if task in summary:
            _plot(task, summary[task], out / f"{task}_curves.png")
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    (out / "table.md").write_text(table(summary))
    return summary


def _plot(task: str, modes: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.6))
    for mode, s in modes.items():
        n = min(len(c) for c in s["curves"])
        steps = [x for x, _ in s["curves"][0][:n]]
        ys = np.array([[y for _, y in c[:n]] for c in s["curves"]])
        ax.plot(steps, ys.mean(0), label=f"{mode} ({s['seeds']} seeds)")
        ax.fill_between(steps, ys.min(0), ys.max(0), alpha=0.15)
    ax.set_xlabel("environment steps")
    ax.set_ylabel("deterministic return (5 episodes)")
    ax.set_title(f"{task}: mean over seeds, band = min..max")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _f(x: float | None, fmt: str) -> str:
    return "–" if x is None or not np.isfinite(x) else format(x, fmt)


def table(summary: dict[str, Any]) -> str:
    lines = ["| task | mode | seeds × steps | final return IQM [95 % CI] | best eval (mean) | "
             "executed violations, eval (train rate) | projected share | ‖z − a‖ | "
             "µs/action train (per call) | µs/action batch-1 / batch-200 | cvxpy µs/action | "
             "cvxpy ÷ layer: train (min) / batch-200 / batch-1 |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for task, modes in summary.items():
        for mode, s in modes.items():
            lo, hi = s["final_return_ci95"]
            lines.append(
                f"| {task} | {mode} | {s['seeds']} × {s['steps'] // 1000}k | "
                f"{s['final_return_iqm']:.0f} [{_f(lo, '.0f')}, {_f(hi, '.0f')}] | "
                f"{s['best_eval_return_mean']:.0f} | {s['eval_violations_total']:.0f} "
                f"({_f(s['train_violation_rate'], '.3f')}) | "
                f"{_f(s['projected_share'], '.3f')} | {_f(s['projection_distance'], '.3f')} | "
                f"{_f(s['train_us_per_action'], '.1f')} ({_f(s['train_us_per_call'], '.0f')}) | "
                f"{_f(s['bench_batch1_us'], '.0f')} / {_f(s['bench_batch_us'], '.1f')} | "
                f"{_f(s['cvxpy_us'], '.0f')} | "
                f"×{_f(s['speedup_train_median'], '.0f')} ({_f(s['speedup_train_min'], '.0f')}) / "
                f"×{_f(s['speedup_batch_median'], '.0f')} / "
                f"×{_f(s['speedup_batch1_median'], '.0f')} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    summarise(Path(sys.argv[1]), Path(sys.argv[2]))
