"""The paper's Table I in the planar MuJoCo world (``examples/compare.py --world
mujoco_planar``).

:func:`run_planar_comparison` evaluates every method on every scenario's test set in the
planar world (:func:`blct.physics.evaluate.evaluate_method`: the learned methods through
the onboard controller, the planners through the shared tracker, every command computed
from MuJoCo's measured state) and writes, with :mod:`blct.experiments.compare`'s table writers:

* ``table1.md`` / ``.csv`` / ``.tex`` — Table I (ours beside the paper's Gazebo figures),
  success over all / solvable instances with collision and timeout rates;
* ``fig3_boxplots.png`` — the metrics' distributions;
* ``per_instance/<scenario>-<method>.json`` — every episode's outcome
  (:func:`blct.physics.evaluate.eval_json`, the ``eval.json`` form);
* ``gifs/<scenario>-<method>.gif`` — test instance 0, rendered by MuJoCo (top-down
  fallback without GL);
* ``summary.json`` — the world's parameters, the commands' checkpoints, every number.

Planning time here is the batched convention (one controller call per control step over
the active teams, shared among them, plus the planners' query), not Table I's batch-one
column of the kinematic comparison.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from blct import scenarios
from blct.physics.model import PlanarParams
from blct.worlds import EvalResult


def outcome_markdown(results: Mapping[str, Mapping[str, EvalResult]],
                     scen: Sequence[str],
                     falls: Mapping[str, Mapping[str, np.ndarray]] | None = None) -> str:
    """Success / collision / timeout episodes (%) per method and scenario; with ``falls``
    (``[method][scenario]`` per-instance flags: the walking world) a fall column too."""
    from blct.experiments.markdown import markdown_rows
    from blct.experiments.paper import LABELS, SHORT, _methods

    kinds = ("success", "collision", "timeout") if falls is None else (
        "success", "collision", "fall", "timeout")
    head = ["method"] + [f"{SHORT.get(s, s)} {w}" for s in scen for w in kinds]
    rows = []
    for m in _methods(results):
        cells = [LABELS.get(m, m)]
        for s in scen:
            r = results[m].get(s)
            if r is None:
                cells += ["—"] * len(kinds)
                continue
            flags: dict[str, Any] = {"success": r.success, "collision": r.collision,
                                     "timeout": r.timeout,
                                     "fall": None if falls is None else falls[m][s]}
            cells += [f"{100 * float(np.mean(flags[k])):.0f}%" for k in kinds]
        rows.append(cells)
    return markdown_rows(head, rows)


def run_planar_comparison(
    scenario_names: Sequence[str] = ("left", "forward", "right"),
    methods: Sequence[str] = ("astar", "rrtstar", "rl", "blct"),
    checkpoints: Mapping[str, Mapping[str, str | Path]] | None = None,
    out: str | Path = "results/compare/mujoco_planar",
    instances: int | None = None,
    gifs: bool = True,
    planar: PlanarParams | None = None,
    actuators: str = "go1",
    workers: int = 1,
    solvability: Mapping[str, Any] | None = None,
    split: str = "standard",
    log: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Table I in the planar world (module docstring) on each scenario's ``split`` test
    set; returns the summary.

    ``planar`` (default: the ``actuators`` preset of :data:`blct.physics.model.ACTUATORS`)
    is the world; ``checkpoints[method][scenario]`` overrides
    :data:`blct.experiments.paper.DEFAULT_CHECKPOINTS` (the same runs as the kinematic Table I);
    ``workers`` processes per evaluation."""
    import torch

    from blct.experiments.run_eval import json_safe, write_json
    from blct.experiments.solvability import load_solvability, solvable_tags
    from blct.experiments.tables import method_metrics
    from blct.physics.evaluate import eval_json, evaluate_method
    from blct.physics.render import episode_gif

    scen, ckpts = resolve_runs(methods, scenario_names, split, checkpoints)
    planar = planar or PlanarParams.preset(actuators)
    tags = solvability if solvability is not None else load_solvability()
    out = Path(out)
    (out / "per_instance").mkdir(parents=True, exist_ok=True)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    start = time.perf_counter()
    results: dict[str, dict[str, EvalResult]] = {m: {} for m in methods}
    extra: dict[str, dict[str, Any]] = {m: {} for m in methods}
    try:
        for s in scen:
            layouts = scenarios.test_set(s, split=split)
            if instances is not None:
                layouts = layouts[: int(instances)]
            verified = solvable_tags(s, [lay.solvable for lay in layouts], tags) \
                if split == "standard" else np.array([lay.solvable for lay in layouts])
            for m in methods:
                result, info = evaluate_method(m, s, ckpts[m].get(s), planar,
                                               workers=workers, record=gifs, layouts=layouts)
                result.solvable = verified
                results[m][s] = result
                steps = int(result.decisions.sum())
                info["control_steps"] = steps
                info["control_steps_per_s"] = steps / info["wall_time_s"]
                write_json(out / "per_instance" / f"{s}-{m}.json", eval_json(result, m, info))
                mm = method_metrics(result)
                log(f"{s:8s} {m:8s} success {mm['success']:.2f} collision "
                    f"{mm['collision']:.2f} timeout {mm['timeout']:.2f} execution "
                    f"{mm['execution_s']:.2f} s length {mm['length_m']:.2f} m "
                    f"[{info['wall_time_s']:.1f} s, {info['control_steps_per_s']:.0f} "
                    "steps/s]")
                if gifs:
                    g = episode_gif(layouts[0], result.trajectories[0],
                                    out / "gifs" / f"{s}-{m}.gif", None, planar)
                    info["gif"] = str(Path("gifs") / f"{s}-{m}.gif")
                    info["gif_renderer"] = g["renderer"]
                    result.trajectories = []
                extra[m][s] = info
    finally:
        torch.set_num_threads(threads)
    wall = time.perf_counter() - start
    world = (f"MuJoCo planar world, actuators {dataclasses.asdict(planar.actuators)}, "
             f"robot {planar.robot_mass} kg, payload {planar.payload_mass} kg, "
             f"{planar.substeps} substeps per 0.1 s control step")
    write_table_one(
        out, results, scen,
        f"# Table I in the planar MuJoCo world: ours (paper, Gazebo)\n\n{world}; "
        f"the {split} test split.\n\n"
        "Success over all instances; planning, execution and length over successful "
        "instances. Planning time per episode on one thread, batched (one controller call "
        "per control step over the active teams, shared among them; planners: + query). "
        "RL and BLCT through the onboard controller (blct.controller), A* and RRT* "
        "through the shared tracker; every command from MuJoCo's measured state.\n\n")
    summary = json_safe({
        "world": "mujoco_planar", "planar": dataclasses.asdict(planar), "scenarios": scen,
        "split": split,
        "methods": list(methods), "instances": instances or scenarios.TEST_SET_SIZE,
        "threads": 1, "workers": workers, "wall_time_s": round(wall, 1),
        "results": {m: {s: {**method_metrics(results[m][s]), **extra[m][s]}
                        for s in results[m]} for m in methods}})
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    return summary


def resolve_runs(methods: Sequence[str], scenario_names: Sequence[str], split: str,
                 checkpoints: Mapping[str, Mapping[str, str | Path]] | None
                 ) -> tuple[list[str], dict[str, dict[str, Any]]]:
    """The scenarios in Table I's order and each method's checkpoints per scenario
    (:data:`blct.experiments.paper.DEFAULT_CHECKPOINTS` overridden by ``checkpoints``),
    after refusing an unknown method, scenario or split and a missing learned checkpoint
    (before any episode runs, in every physics world)."""
    from blct.experiments.checkpoints import existing_checkpoint
    from blct.experiments.methods import LEARNED
    from blct.experiments.paper import DEFAULT_CHECKPOINTS, METHODS, _order

    for m in methods:
        if m not in METHODS:
            raise ValueError(f"unknown method {m!r}; choose from {METHODS}")
    for s in scenario_names:
        scenarios.make_generator(s)
    if split not in scenarios.SPLITS:
        raise ValueError(f"unknown split {split!r}; splits: {', '.join(scenarios.SPLITS)}")
    scen = _order(scenario_names)
    ckpts: dict[str, dict[str, Any]] = {
        m: {**DEFAULT_CHECKPOINTS.get(m, {}), **(checkpoints or {}).get(m, {})}
        for m in methods}
    for m in methods:
        for s in scen:
            if m not in LEARNED:
                continue
            # as the kinematic table finds them: the given path, else the run a comparison
            # trained (runs/compare/<s>-<mode>); the physics worlds train none themselves
            found = existing_checkpoint(m, s, ckpts[m].get(s))
            if found is None:
                raise FileNotFoundError(f"{m} on {s}: checkpoint {ckpts[m].get(s)!r} not "
                                        "found; pass --checkpoints method.scenario=path "
                                        "(or train it: python examples/compare.py)")
            ckpts[m][s] = str(found)
    return scen, ckpts


#: A walking table's margin columns: key, Markdown / LaTeX heading, unit.
MARGINS = (("min_clearance_median_m", "min. clearance median (min)", "m"),
           ("near_wall_share", "steps within 10 cm", "%"))


def _margin_cells(m: Mapping[str, float] | None, latex: bool = False) -> list[str]:
    """One scenario's margin cells: ``median (min)`` clearance in m and the near share."""
    dash = "--" if latex else "—"
    if m is None:
        return [dash, dash]

    def num(x: float, fmt: str) -> str:
        return dash if x is None or not np.isfinite(x) else format(x, fmt)

    pct = "\\%" if latex else "%"
    near = m.get("near_wall_share", math.nan)
    return [f"{num(m.get('min_clearance_median_m', math.nan), '.3f')} "
            f"({num(m.get('min_clearance_min_m', math.nan), '.3f')})",
            dash if not np.isfinite(near) else f"{100 * near:.0f}{pct}"]


def margins_markdown(margins: Mapping[str, Mapping[str, Mapping[str, float]]],
                     scen: Sequence[str]) -> str:
    """Per method and scenario (``margins[method][scenario]``): the median over episodes of
    each episode's minimum clearance (m) with the smallest in brackets, and the share of
    decision steps with a body within 10 cm of a wall."""
    from blct.experiments.markdown import markdown_rows
    from blct.experiments.paper import LABELS, SHORT

    head = ["method"] + [f"{SHORT.get(s, s)} {h}" for s in scen for _, h, _ in MARGINS]
    rows = [[LABELS.get(m, m)] + [c for s in scen for c in _margin_cells(margins[m].get(s))]
            for m in margins]
    return markdown_rows(head, rows)


def margins_csv(margins: Mapping[str, Mapping[str, Mapping[str, float]]],
                scen: Sequence[str]) -> str:
    """The margins (and falls) as rows of Table I's long-format CSV (no paper value)."""
    lines = []
    for m in margins:
        for s in scen:
            for key, value in (margins[m].get(s) or {}).items():
                v = "" if value is None or not np.isfinite(value) else f"{value:.6g}"
                lines.append(f"{m},{s},{key},{v},")
    return "".join(line + "\n" for line in lines)


def margins_latex(margins: Mapping[str, Mapping[str, Mapping[str, float]]],
                  scen: Sequence[str]) -> str:
    """The walking world's outcomes and margins as a second LaTeX table: per scenario the
    collision, fall and timeout rates, the median (smallest) minimum clearance and the
    share of steps within 10 cm of a wall."""
    from blct.experiments.paper import LABELS

    cols = ("Coll.", "Fall", "Timeout", "Clearance (m)", "$<$10 cm")
    n = len(cols)
    spec = "|c||" + "||".join(["c" * n] * len(scen)) + "|"
    group = " & ".join(f"\\multicolumn{{{n}}}{{c||}}{{{s.capitalize()}}}" for s in scen)
    group = group[: group.rfind("c||")] + "c|" + group[group.rfind("c||") + 3:]
    lines = [
        "% generated by blct.physics.table.margins_latex",
        "\\begin{table*}[ht]",
        "\\caption{Walking world: collision, fall and timeout episodes; each episode's "
        "minimum clearance of any robot geom or the payload to a wall, median over the "
        "episodes (smallest in parentheses); share of decision steps within 10 cm of a "
        "wall.}",
        "\\centering",
        "\\footnotesize",
        f"\\begin{{tabular}}{{{spec}}}\\hline",
        f"Method & {group}\\\\\\cline{{2-{1 + n * len(scen)}}}",
        " & " + " & ".join([" & ".join(cols)] * len(scen)) + "\\\\",
        "\\hline\\hline",
    ]
    for m in margins:
        cells = []
        for s in scen:
            mm = margins[m].get(s)
            if mm is None:
                cells += ["--"] * n
                continue
            cells += [f"{100 * mm[k]:.0f}\\%" for k in ("collision", "fall", "timeout")]
            cells += _margin_cells(mm, latex=True)
        lines.append(f"{LABELS.get(m, m)} & " + " & ".join(cells) + "\\\\ \\hline")
    lines += ["\\end{tabular}", "\\end{table*}"]
    return "\n".join(lines) + "\n"


def write_table_one(out: Path, results: Mapping[str, Mapping[str, EvalResult]],
                    scen: Sequence[str], header: str,
                    falls: Mapping[str, Mapping[str, np.ndarray]] | None = None,
                    margins: Mapping[str, Mapping[str, Mapping[str, float]]] | None = None
                    ) -> None:
    """A physics world's Table I files in ``out``: ``table1.md`` (``header``, then the
    table, the outcome rates — with a fall column given ``falls`` — the clearance
    margins given ``margins`` and success over solvable instances), ``table1.csv``,
    ``table1.tex`` and ``fig3_boxplots.png``.

    ``margins[method][scenario]`` (the walking world): ``collision``, ``fall``,
    ``timeout`` (rates), ``min_clearance_median_m``, ``min_clearance_min_m`` (m) and
    ``near_wall_share``; they become a section of ``table1.md`` (:func:`margins_markdown`),
    rows of ``table1.csv`` and a second table in ``table1.tex`` (:func:`margins_latex`)."""
    from blct.experiments.plots import box_plots
    from blct.experiments.tables import csv_table, latex_table, markdown_table, success_markdown

    clearance = "" if margins is None else (
        "\n## Clearance to the walls (MuJoCo geometry, every control tick)\n\n"
        "Each episode's minimum clearance — the smallest distance of any robot geom (legs and "
        "feet included) or the payload to a wall — median over the episodes, the smallest "
        "in brackets (m); and the share of decision steps in which some geom came within "
        "10 cm of a wall.\n\n" + margins_markdown(margins, scen))
    (out / "table1.md").write_text(
        header + markdown_table(results, scen) + "\n## Outcomes (% of episodes)\n\n"
        + (outcome_markdown(results, scen) if falls is None
           else outcome_markdown(results, scen, falls))
        + clearance
        + "\n## Success over all and over solvable instances\n\n"
        + success_markdown(results, scen))
    (out / "table1.csv").write_text(
        csv_table(results, scen) + ("" if margins is None else margins_csv(margins, scen)))
    (out / "table1.tex").write_text(
        latex_table(results, scen)
        + ("" if margins is None else "\n" + margins_latex(margins, scen)))
    box_plots(results, out / "fig3_boxplots.png", scen)
