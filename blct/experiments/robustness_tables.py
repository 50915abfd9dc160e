"""Tables and heat maps of a robustness sweep (:func:`blct.experiments.robustness.sweep`).

``results[scenario][split][method][world]`` reports → markdown tables (success, collisions
and timeouts per preset; success per subset; safety margins), the τ × σ heat maps, and a
JSON copy without the per-instance lists (those go to ``per_instance.json``).
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from blct.experiments.markdown import markdown_rows
from blct.experiments.paper import LABELS
from blct.experiments.robustness import SUBSETS, cell_name

KEYS = ["scenario", "split", "method"]


def _pct(x: float | None) -> str:
    return "–" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{100 * x:.1f}"


def preset_table(results: Mapping[str, Any], presets: Sequence[str]) -> str:
    """Success / collision / timeout (%) of every method under every preset."""
    head = KEYS + [f"{p}: success / coll. / timeout (%)" for p in presets]
    rows = []
    for sc, by_split in results.items():
        for sp, by_method in by_split.items():
            for m, worlds in by_method.items():
                cells = []
                for p in presets:
                    r = worlds.get(p, {})
                    cells.append(f"{_pct(r.get('success_rate'))} / "
                                 f"{_pct(r.get('collision_rate'))} / "
                                 f"{_pct(r.get('timeout_rate'))}")
                rows.append([sc, sp, LABELS.get(m, m), *cells])
    return markdown_rows(head, rows)


def subset_table(results: Mapping[str, Any], world: str) -> str:
    """Success (%) per subset of each split under ``world`` (instances in brackets)."""
    rows = []
    for sc, by_split in results.items():
        for sp, by_method in by_split.items():
            for m, worlds in by_method.items():
                subs = worlds.get(world, {}).get("subsets", {})
                cells = [f"{_pct(subs.get(s, {}).get('success_rate'))} "
                         f"({subs.get(s, {}).get('instances', 0)})" for s in SUBSETS]
                rows.append([sc, sp, LABELS.get(m, m), *cells])
    return markdown_rows(KEYS + list(SUBSETS), rows)


def margin_table(results: Mapping[str, Any], worlds_: Sequence[str]) -> str:
    """Minimum clearance (m, over every episode and seed) and share of steps within 10 cm."""
    head = KEYS + [f"{w}: min clearance m / near-wall %" for w in worlds_]
    rows = []
    for sc, by_split in results.items():
        for sp, by_method in by_split.items():
            for m, worlds in by_method.items():
                cells = []
                for w in worlds_:
                    r = worlds.get(w, {})
                    c = r.get("min_clearance_m")
                    cells.append(("–" if c is None else f"{c:.3f}") + " / "
                                 + _pct(r.get("near_wall_share")))
                rows.append([sc, sp, LABELS.get(m, m), *cells])
    return markdown_rows(head, rows)


def heatmaps(results: Mapping[str, Any], taus: Sequence[float], sigmas: Sequence[float],
             grid: str, split: str, path: str | Path) -> None:
    """Success over the τ × σ grid: one panel per (scenario, method)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    scen = list(results)
    methods = list(next(iter(results.values()))[split])
    fig, axes = plt.subplots(len(scen), len(methods), squeeze=False,
                             figsize=(2.6 * len(methods) + 1, 2.3 * len(scen) + 0.6))
    im = None
    for i, sc in enumerate(scen):
        for j, m in enumerate(methods):
            worlds = results[sc][split][m]
            grid_vals = np.array([[worlds.get(cell_name(t, s, grid), {}).get(
                "success_rate", np.nan) for s in sigmas] for t in taus])
            ax = axes[i, j]
            im = ax.imshow(grid_vals, vmin=0, vmax=1, cmap="viridis", origin="lower")
            for a in range(len(taus)):
                for b in range(len(sigmas)):
                    v = grid_vals[a, b]
                    ax.text(b, a, "–" if np.isnan(v) else f"{100 * v:.0f}", ha="center",
                            va="center", color="w" if v < 0.6 else "k", fontsize=8)
            ax.set_xticks(range(len(sigmas)), [f"{s:g}" for s in sigmas])
            ax.set_yticks(range(len(taus)), [f"{t:g}" for t in taus])
            if i == len(scen) - 1:
                ax.set_xlabel("noise σ (m/s, rad/s)")
            if j == 0:
                ax.set_ylabel(f"{sc}\nlag τ (s)")
            if i == 0:
                ax.set_title(LABELS.get(m, m))
    fig.suptitle(f"success (%) on the {split} split, grid '{grid}'", fontsize=10)
    fig.tight_layout()
    if im is not None:
        fig.colorbar(im, ax=axes, shrink=0.6, label="success")
    fig.savefig(path, dpi=110)
    plt.close(fig)


def strip_per_instance(results: Any) -> Any:
    if isinstance(results, dict):
        return {k: strip_per_instance(v) for k, v in results.items() if k != "per_instance"}
    return results


def write_all(results: Mapping[str, Any], out: str | Path, taus: Sequence[float],
              sigmas: Sequence[float], grids: Sequence[str], presets: Sequence[str],
              meta: Mapping[str, Any]) -> None:
    """Every table, heat map and JSON of a sweep into ``out``."""
    from blct.experiments.run_eval import json_safe

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "table.md").write_text(preset_table(results, presets))
    focus = "go1" if "go1" in presets else presets[-1]
    (out / "subsets.md").write_text(subset_table(results, focus))
    (out / "margins.md").write_text(margin_table(results, presets))
    splits = list(next(iter(results.values())))
    for grid in grids:
        for split in splits:
            heatmaps(results, taus, sigmas, grid, split, out / f"heatmap_{grid}_{split}.png")
    summary = {"meta": dict(meta), "results": strip_per_instance(results)}
    (out / "summary.json").write_text(json.dumps(json_safe(summary), indent=1,
                                                 allow_nan=False) + "\n")
    per = {sc: {sp: {m: {w: r.get("per_instance") for w, r in worlds.items()}
                     for m, worlds in by_m.items()} for sp, by_m in by_sp.items()}
           for sc, by_sp in results.items()}
    (out / "per_instance.json").write_text(json.dumps(json_safe(per)) + "\n")
