"""Table I as text: Markdown (ours beside the paper's), success and timing breakdowns,
LaTeX laid out as the paper's, and long-format CSV."""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from blct.experiments.markdown import markdown_rows
from blct.experiments.paper import (
    LABELS,
    METRICS,
    PAPER_TABLE_I,
    SHORT,
    Results,
    _methods,
    _scenarios,
)
from blct.worlds import EvalResult

__all__ = ["method_metrics", "table_rows", "markdown_table", "success_markdown",
           "timing_markdown", "latex_table", "csv_table"]


def method_metrics(result: EvalResult) -> dict[str, float]:
    """Table I numbers of one evaluation (means over successful instances, rates in [0, 1])."""
    s = result.summary()
    return {
        "instances": s["instances"],
        "success": s["success_rate"],
        "success_solvable": s["success_rate_solvable"],
        "solvable": int(np.asarray(result.solvable, bool).sum()),
        "collision": s["collision_rate"],
        "timeout": s["timeout_rate"],
        "planning_s": s["planning_time_per_episode_s"],
        "planning_per_decision_s": s["planning_time_per_decision_s"],
        "execution_s": s["execution_time_s"],
        "length_m": s["path_length_m"],
    }



def table_rows(results: Results,
               scenarios_: Sequence[str] | None = None) -> list[dict[str, Any]]:
    """Long-format rows ``{method, scenario, metric, ours, paper}`` of Table I plus the
    success over solvable instances and their count (``paper`` is NaN where the paper
    has no value)."""
    rows = []
    for m in _methods(results):
        for s in _scenarios(results, scenarios_):
            if s not in results[m]:
                continue
            ours = method_metrics(results[m][s])
            paper = PAPER_TABLE_I.get(m, {}).get(s, {})
            for key in (*METRICS, "success_solvable", "solvable", "collision"):
                rows.append({"method": m, "scenario": s, "metric": key, "ours": ours[key],
                             "paper": paper.get(key, math.nan)})
    return rows


def _fmt(value: float, unit: str, latex: bool = False) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "--" if latex else "—"
    if unit == "%":
        return f"{100 * value:.0f}" + ("\\%" if latex else "%")
    if unit == "s" and abs(value) < 0.01:
        return f"{value:.4f}"
    if unit == "s" and abs(value) < 1:
        return f"{value:.3f}"
    return f"{value:.2f}"


def _cell(m: str, s: str, key: str, results: Results, latex: bool = False) -> str:
    unit = METRICS[key][1]
    if s not in results[m]:
        ours = "--" if latex else "—"
    else:
        ours = _fmt(method_metrics(results[m][s])[key], unit, latex)
    paper = PAPER_TABLE_I.get(m, {}).get(s, {}).get(key)
    return ours if paper is None else f"{ours} ({_fmt(paper, unit, latex)})"


def markdown_table(results: Results, scenarios_: Sequence[str] | None = None) -> str:
    """Table I in Markdown: one row per method, each cell ``ours (paper)``."""
    scen = _scenarios(results, scenarios_)
    head = ["method"] + [f"{METRICS[k][0]} {SHORT.get(s, s)}" for k in METRICS for s in scen]
    return markdown_rows(head, ([LABELS.get(m, m)] + [_cell(m, s, k, results)
                                                     for k in METRICS for s in scen]
                                for m in _methods(results)))


def success_markdown(results: Results, scenarios_: Sequence[str] | None = None) -> str:
    """Success over all instances and over the solvable ones (with their count)."""
    scen = _scenarios(results, scenarios_)
    head = ["method"] + [f"{SHORT.get(s, s)} {w}" for s in scen
                         for w in ("all", "solvable", "collisions")]
    rows = []
    for m in _methods(results):
        cells = [LABELS.get(m, m)]
        for s in scen:
            if s not in results[m]:
                cells += ["—"] * 3
                continue
            mm = method_metrics(results[m][s])
            cells += [_fmt(mm["success"], "%"),
                      f"{_fmt(mm['success_solvable'], '%')} (of {mm['solvable']})",
                      _fmt(mm["collision"], "%")]
        rows.append(cells)
    return markdown_rows(head, rows)


def timing_markdown(results: Results, batch1: Mapping[str, Mapping[str, np.ndarray]],
                    scenarios_: Sequence[str] | None = None) -> str:
    """Planning time per episode two ways, over successful instances: evaluate's batched
    convention (Table I) and each instance alone (``batch1[method][scenario]``, per-instance
    seconds), the way one team runs it and the paper measured it."""
    scen = _scenarios(results, scenarios_)
    head = ["method"] + [f"{SHORT.get(s, s)} {w}" for s in scen
                         for w in ("batched", "alone", "alone per decision")]
    rows = []
    for m in _methods(results):
        cells = [LABELS.get(m, m)]
        for s in scen:
            r = results[m].get(s)
            alone = (batch1.get(m) or {}).get(s)
            if r is None:
                cells += ["—"] * 3
                continue
            cells.append(_fmt(method_metrics(r)["planning_s"], "s"))
            if alone is None:
                cells += ["—"] * 2
                continue
            ok = np.asarray(r.success, bool)
            alone = np.asarray(alone, float)
            mean = float(alone[ok].mean()) if ok.any() else math.nan
            per = float((alone / np.maximum(r.decisions, 1)).mean())
            cells += [_fmt(mean, "s"), f"{1e3 * per:.2f} ms"]
        rows.append(cells)
    return markdown_rows(head, rows)



def latex_table(results: Results, scenarios_: Sequence[str] | None = None) -> str:
    """Table I as a LaTeX ``table`` (cells ``ours (paper)``), laid out as the paper's."""
    scen = _scenarios(results, scenarios_)
    n = len(scen)
    titles = {"success": "Success Rate", "planning_s": "Planning Time (s)",
              "execution_s": "Execution Time (s)", "length_m": "Total Path Length (m)"}
    spec = "|c||" + "||".join(["c" * n] * len(METRICS)) + "|"
    group = " & ".join(f"\\multicolumn{{{n}}}{{c||}}{{{titles[k]}}}" for k in METRICS)
    group = group[: group.rfind("c||")] + "c|" + group[group.rfind("c||") + 3:]
    names = " & ".join(s.capitalize() for s in scen)
    lines = [
        "% generated by blct.experiments.tables.latex_table: each cell is ours (paper)",
        "\\begin{table*}[ht]",
        "\\caption{Ours (paper's Table I in parentheses). Planning time, execution time and "
        "total path length over successful instances.}",
        "\\centering",
        "\\footnotesize",
        f"\\begin{{tabular}}{{{spec}}}\\hline",
        f"Method & {group}\\\\\\cline{{2-{1 + n * len(METRICS)}}}",
        " & " + " & ".join([names] * len(METRICS)) + "\\\\",
        "\\hline\\hline",
    ]
    for m in _methods(results):
        cells = [_cell(m, s, k, results, latex=True) for k in METRICS for s in scen]
        lines.append(f"{LABELS.get(m, m)} & " + " & ".join(cells) + "\\\\ \\hline")
    lines += ["\\end{tabular}", "\\end{table*}"]
    return "\n".join(lines) + "\n"


def csv_table(results: Results, scenarios_: Sequence[str] | None = None) -> str:
    """:func:`table_rows` as CSV text."""
    buf = io.StringIO()
    w = csv.DictWriter(buf, ["method", "scenario", "metric", "ours", "paper"],
                       lineterminator="\n")
    w.writeheader()
    for r in table_rows(results, scenarios_):
        w.writerow({**r, "ours": _num(r["ours"]), "paper": _num(r["paper"])})
    return buf.getvalue()


def _num(x: float) -> str:
    return "" if isinstance(x, float) and math.isnan(x) else f"{x:.6g}"
