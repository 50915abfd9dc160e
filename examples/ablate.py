"""The gradient-mode ablation: every lower-level mode plus the plain-RL baseline.

Runs (unless ``--aggregate-only``) two Hydra multiruns of ``examples/dqct.py`` — the QP
modes ``detached,straight_through,implicit`` and ``lower=none`` — over the scenarios and
seeds, then aggregates their run folders into ``<out>/ablation.md`` / ``.csv`` and
``<out>/ablation_curves.png``.

    python examples/ablate.py --scenarios left forward right --seeds 0 1 2
    python examples/ablate.py --launcher joblib            # local processes in parallel
    python examples/ablate.py --launcher submitit_slurm    # a SLURM cluster (hydra-submitit)
    python examples/ablate.py --aggregate-only multirun/<time>

The sweep itself is plain Hydra: ``--launcher`` selects ``hydra/launcher=<name>``
(``basic`` runs sequentially here; ``joblib``, ``submitit_slurm`` and ``ray`` need their
``hydra-*-launcher`` plugin installed), so the same command runs on a cluster.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import subprocess
import sys
from datetime import datetime
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
MODES = ("none", "detached", "straight_through", "implicit")


def sweep(out: Path, scenarios: list[str], seeds: list[int], launcher: str,
          overrides: list[str]) -> None:
    common = [f"+scenario={','.join(scenarios)}", f"seed={','.join(map(str, seeds))}",
              f"hydra/launcher={launcher}", f"hydra.sweep.dir={out}", "eval.gif=false",
              *overrides]
    runs = [["lower.gradient=detached,straight_through,implicit"], ["lower=none"]]
    for extra in runs:
        cmd = [sys.executable, str(ROOT / "examples" / "dqct.py"), "-m", *common, *extra]
        print("+", " ".join(cmd), flush=True)
        subprocess.run(cmd, check=True)


def steps_to(rows: list[dict[str, str]], key: str, level: float) -> float:
    for r in rows:
        v = r.get(key)
        if v not in (None, "") and not math.isnan(float(v)) and float(v) >= level:
            return float(r["steps"])
    return float("nan")


def _series(rows: list[dict[str, str]], key: str) -> tuple[list[float], list[float]]:
    pts = [(float(r["steps"]) / 1e3, float(r[key])) for r in rows
           if r.get(key) not in (None, "")]
    return [p[0] for p in pts], [p[1] for p in pts]


def collect(out: Path) -> list[dict]:
    results = []
    for ev in sorted(out.glob("**/eval.json")):
        run = ev.parent
        summary = json.loads(ev.read_text())
        rows = list(csv.DictReader((run / "metrics.csv").open()))
        active = [float(r["lower/active_mean"]) for r in rows if r.get("lower/active_mean")]
        results.append({
            "scenario": summary["scenario"],
            "mode": summary["lower"],
            "seed": int(str(run.name).rsplit("seed", 1)[-1]) if "seed" in run.name else 0,
            "success": summary["success_rate"],
            "collision": summary["collision_rate"],
            "steps_to_80": steps_to(rows, "val/success_rate", 0.8),
            "active_constraints": float(np.mean(active)) if active else float("nan"),
            "curve": _series(rows, "episode/success_smoothed"),
            "val_curve": _series(rows, "val/success_rate"),
        })
    return results


def mean_std(xs: list[float]) -> str:
    xs = [x for x in xs if not math.isnan(x)]
    if not xs:
        return "—"
    return f"{np.mean(xs):.3g} ± {np.std(xs):.2g}" if len(xs) > 1 else f"{xs[0]:.3g}"


def write_table(results: list[dict], out: Path) -> None:
    keys = sorted({(r["scenario"], r["mode"]) for r in results},
                  key=lambda k: (k[0], MODES.index(k[1])))
    lines = ["| scenario | mode | seeds | test success | collisions | steps to 80% val. success"
             " | active constraints / step |", "|---|---|---|---|---|---|---|"]
    rows = []
    for scen, mode in keys:
        rs = [r for r in results if r["scenario"] == scen and r["mode"] == mode]
        never = sum(math.isnan(r["steps_to_80"]) for r in rs)
        reach = mean_std([r["steps_to_80"] for r in rs]) + (f" ({never} never)" if never else "")
        cells = [scen, mode, str(len(rs)), mean_std([r["success"] for r in rs]),
                 mean_std([r["collision"] for r in rs]), reach,
                 mean_std([r["active_constraints"] for r in rs])]
        lines.append("| " + " | ".join(cells) + " |")
        rows.append(cells)
    (out / "ablation.md").write_text("\n".join(lines) + "\n")
    with (out / "ablation.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["scenario", "mode", "seeds", "test_success", "collisions", "steps_to_80",
                    "active_constraints"])
        w.writerows(rows)
    print("\n".join(lines))


def plot(results: list[dict], out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scen = sorted({r["scenario"] for r in results})
    fig, axes = plt.subplots(2, len(scen), figsize=(4.2 * len(scen), 6.0), squeeze=False)
    for col, s in enumerate(scen):
        for row, (key, label) in enumerate((
                ("val_curve", "validation success (held-out maps)"),
                ("curve", "training success (smoothed)"))):
            ax = axes[row][col]
            for i, mode in enumerate(MODES):
                runs = [x for x in results if x["scenario"] == s and x["mode"] == mode]
                for j, r in enumerate(runs):
                    ax.plot(*r[key], "o-" if row == 0 else "-", color=f"C{i}", alpha=0.75,
                            markersize=3, label=mode if j == 0 else None)
            ax.set_title(s)
            ax.set_xlabel("environment steps (thousands)")
            ax.set_ylabel(label)
            ax.set_ylim(-0.02, 1.02)
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "ablation_curves.png", dpi=110)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenarios", nargs="+", default=["left", "forward", "right"])
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    ap.add_argument("--launcher", default="basic")
    ap.add_argument("--out", type=Path, default=None, help="sweep folder (default multirun/)")
    ap.add_argument("--aggregate-only", type=Path, default=None, metavar="SWEEP_DIR")
    ap.add_argument("overrides", nargs="*", help="extra Hydra overrides, e.g. "
                    "train.total_steps=200000")
    args = ap.parse_args()
    if args.aggregate_only:
        out = args.aggregate_only
    else:
        out = args.out or ROOT / "multirun" / f"ablation-{datetime.now():%Y-%m-%d_%H-%M-%S}"
        sweep(out, args.scenarios, args.seeds, args.launcher, args.overrides)
    results = collect(out)
    if not results:
        sys.exit(f"no eval.json under {out}")
    write_table(results, out)
    plot(results, out)
    print(f"wrote {out / 'ablation.md'} and {out / 'ablation_curves.png'}")


if __name__ == "__main__":
    main()
