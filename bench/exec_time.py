"""Where BLCT's execution time goes under go1 (issue 11's "≤ 10 % over the ideal world").

Part 1, eval only (the default checkpoints ``runs/readme/<s>-detached|none``, standard
split, noise seeds 0, 1, 2; the ideal world once): each part of the go1 preset alone and
together, and the go1 world with each of the lower level's robust options switched off —
or, for ``lag_objective``, on. Part 2: forward trained five times with
``sim.lower.lag_objective=true`` (at ``lower.projection_coef=0``, the default when they were
made) against the 800k gradient-mode ablation's five ``detached`` runs at that default
(``multirun/abl800``) and at today's (``projection_coef`` 0.1 since 2026-12-22,
``multirun/abl800pc``), read from their run folders' ``eval.json``.

    nice .venv/bin/python bench/exec_time.py          # writes into results/robustness/exec_time
    # part 2's runs (≈ 2 min each):
    python examples/dqct.py +scenario=forward seed=<k> sim.lower.lag_objective=true \\
        lower.projection_coef=0 eval.gif=false hydra.run.dir=multirun/lag_objective/forward-seed<k>

Writes ``exec_time.json`` and ``exec_time.md`` into ``--out``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import sys
from pathlib import Path

from blct import scenarios
from blct.experiments.methods import method_factory
from blct.experiments.robustness import evaluate_world
from blct.model.locomotion import preset

#: where the records go (relative to the working directory, the repository root)
OUT = "results/robustness/exec_time"
RUNS = {"blct": "runs/readme/{s}-detached/checkpoints/best.pt",
        "rl": "runs/readme/{s}-none/checkpoints/best.pt"}
GO1, IDEAL = preset("go1"), preset("ideal")
WORLDS = {
    "ideal": IDEAL,
    "accel only": dataclasses.replace(IDEAL, accel_max=GO1.accel_max),
    "lag only": dataclasses.replace(IDEAL, tau=GO1.tau),
    "lag + accel": dataclasses.replace(IDEAL, tau=GO1.tau, accel_max=GO1.accel_max),
    "go1": GO1,
}
#: go1 with one lower-level option changed (BLCT only)
OPTIONS = {"go1, tube 0": {"tube": 0.0}, "go1, lag_rate off": {"lag_rate": False},
           "go1, predict_lag off": {"predict_lag": False},
           "go1, lag_objective on": {"lag_objective": True}}
ABLATION_C0 = "multirun/abl800/forward-qp-detached-seed{k}"
ABLATION = "multirun/abl800pc/forward-qp-detached-seed{k}"
LAG_OBJECTIVE = "multirun/lag_objective/forward-seed{k}"


def _row(rep: dict) -> dict:
    return {"success": rep["success_rate"], "collision": rep["collision_rate"],
            "execution_time_s": rep["execution_time_s"]}


def part1(scenarios_: list[str]) -> dict:
    res: dict = {}
    for sc in scenarios_:
        layouts = scenarios.test_set(sc)
        for m, ckpt in RUNS.items():
            make, info = method_factory(m, sc, layouts, ckpt.format(s=sc))
            params = info["params"]
            cases = [(name, world, {}) for name, world in WORLDS.items()]
            if m == "blct":
                cases += [(name, GO1, lower) for name, lower in OPTIONS.items()]
            for name, world, lower in cases:
                p = dataclasses.replace(params, lower=dataclasses.replace(params.lower, **lower))
                rep, _ = evaluate_world(make, sc, p, world, (0, 1, 2), layouts,
                                        info["context"])
                res.setdefault(sc, {}).setdefault(m, {})[name] = _row(rep)
                print(sc, m, name, res[sc][m][name], flush=True)
    return res


def part2() -> dict:
    out: dict = {}
    for label, pattern in (("default (ablation, detached; projection_coef 0.1)", ABLATION),
                           ("projection_coef 0 (default until 2026-12-22)", ABLATION_C0),
                           ("lag_objective (projection_coef 0)", LAG_OBJECTIVE)):
        seeds = []
        for k in range(5):
            path = Path(pattern.format(k=k)) / "eval.json"
            if not path.exists():
                print(f"missing {path}: part 2 skips {label!r}", file=sys.stderr)
                seeds = []
                break
            rob = json.loads(path.read_text())["robustness"]
            std, hard = rob["standard"], rob["hard"]
            seeds.append({
                "seed": k,
                "ideal_s": std["ideal"]["execution_time_s"],
                "go1_s": std["go1"]["execution_time_s"],
                "loss": std["go1"]["execution_time_s"] / std["ideal"]["execution_time_s"] - 1,
                "hard_go1_success": hard["go1"]["success_rate"],
                "hard_go1_collision": hard["go1"]["collision_rate"]})
        if seeds:
            out[label] = seeds
    return out


def seed_cells(seeds: list[dict]) -> dict[str, str]:
    """The per-training-seed table cells of ``part2``-style records (this file's and
    ``where.py``'s): the losses and their median and mean, hard/go1 success and its mean."""
    loss = [100 * s["loss"] for s in seeds]
    hard = [100 * s["hard_go1_success"] for s in seeds]
    return {"loss": " / ".join(f"{x:+.1f}" for x in loss) + " %",
            "median": f"{statistics.median(loss):+.1f} %",
            "mean": f"{statistics.mean(loss):+.1f} %",
            "hard": " / ".join(f"{x:.1f}" for x in hard),
            "hard_mean": f"{statistics.mean(hard):.1f}"}


def markdown(res: dict, runs: dict) -> str:
    lines = ["# BLCT's execution time under go1, decomposed", "",
             "Standard split, success % / collision % / execution time s (over successes),",
             "noise seeds 0–2; loss = over the same checkpoint's ideal-world time.", ""]
    for sc, by_method in res.items():
        lines += [f"## {sc}", "", "| world | BLCT | loss | RL | loss |", "|---|---|---|---|---|"]
        names = list(WORLDS) + list(OPTIONS)
        for name in names:
            cells = []
            for m in ("blct", "rl"):
                r = by_method.get(m, {}).get(name)
                if r is None:
                    cells += ["–", "–"]
                    continue
                ideal = by_method[m]["ideal"]["execution_time_s"]
                cells += [f"{100 * r['success']:.1f} / {100 * r['collision']:.1f} / "
                          f"{r['execution_time_s']:.3f}",
                          f"{100 * (r['execution_time_s'] / ideal - 1):+.1f} %"]
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
        lines.append("")
    if runs:
        lines += ["## forward, five training seeds", "",
                  "| config | ideal → go1 loss per seed | median | hard/go1 success % per seed |"
                  " mean |", "|---|---|---|---|---|"]
        for label, seeds in runs.items():
            c = seed_cells(seeds)
            lines.append(f"| {label} | {c['loss']} | {c['median']} | {c['hard']} | "
                         f"{c['hard_mean']} |")
        lines.append("")
    return "\n".join(lines)


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenarios", nargs="+", default=["forward", "left", "right"],
                    choices=scenarios.SCENARIOS)
    ap.add_argument("--out", default=OUT, help="folder for exec_time.json and exec_time.md")
    return ap


def main(argv: list[str] | None = None) -> None:
    args = parser().parse_args(argv)
    res = part1(args.scenarios)
    runs = part2()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "exec_time.json").write_text(json.dumps(
        {"worlds": {k: dataclasses.asdict(v) for k, v in WORLDS.items()},
         "options": OPTIONS, "results": res, "training_seeds": runs}, indent=1) + "\n")
    (out / "exec_time.md").write_text(markdown(res, runs))
    print(markdown(res, runs))


if __name__ == "__main__":
    main()
