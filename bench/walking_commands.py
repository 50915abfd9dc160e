"""What BLCT and RL command the walking Go1s, and how that goes with the falls.

Walks the first ``--count`` instances of each scenario's standard test set with the
default checkpoints (``runs/readme/<s>-detached`` BLCT, ``<s>-none`` RL; the onboard
controller, ``fallback="solver"``, as ``blct.physics.walking.evaluate``) and records every
decision's per-robot own-frame command (``run_episode``'s trace, after the team's
saturation). Per episode: the share of decisions with a robot's lateral command at its
limit (|v_y| > 0.38 of 0.4 m/s) and yaw-rate command at its limit (|ω| > 0.9 of
1 rad/s), the mean and largest step-to-step change of the yaw-rate command (rad/s per
0.1 s decision), the largest trunk tilt. Grouped by outcome.

    nice .venv/bin/python bench/walking_commands.py --scenarios left forward --count 30

Writes ``commands.json`` and ``commands.md`` into ``--out`` (``results/physics/walking``).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

#: where the records go (relative to the working directory, the repository root)
OUT = "results/physics/walking"
MODES = {"BLCT": "detached", "RL": "none"}
FEATURES = ("vy_at_limit", "omega_at_limit", "mean_domega", "max_domega", "max_tilt")


def episode_features(trace: list[dict], max_tilt: float) -> dict[str, float]:
    C = np.stack([t["command"] for t in trace])  # (T, 2, 3): per robot v_x, v_y, ω
    dw = np.abs(np.diff(C[..., 2], axis=0)) if len(C) > 1 else np.zeros((1, 2))
    return {"vy_at_limit": float((np.abs(C[..., 1]) > 0.38).mean()),
            "omega_at_limit": float((np.abs(C[..., 2]) > 0.9).mean()),
            "mean_domega": float(dw.mean()), "max_domega": float(dw.max()),
            "max_tilt": float(max_tilt)}


def walk(scenario: str, mode: str, count: int) -> list[dict]:
    from blct.controller import Controller
    from blct.physics.walking.episodes import run_episode
    from blct.physics.walking.team import TeamWorldParams, WalkingTeam
    from blct.scenarios import test_set

    ctrl = Controller.load(f"runs/readme/{scenario}-{mode}", fallback="solver")
    rows = []
    for i, lay in enumerate(test_set(scenario)[:count]):
        ctrl.set_map(lay)
        ctrl.reset()
        trace: list[dict] = []
        res = run_episode(WalkingTeam(lay.walls, lay.start, TeamWorldParams()), ctrl, lay.goal,
                          trace=trace)
        rows.append({"index": i, "outcome": res.outcome, **episode_features(trace, res.max_tilt)})
        print(scenario, mode, rows[-1], flush=True)
    return rows


def grouped(rows: list[dict]) -> dict[str, dict[str, float]]:
    out: dict[str, dict[str, float]] = {}
    for outcome in sorted({r["outcome"] for r in rows}):
        sel = [r for r in rows if r["outcome"] == outcome]
        out[outcome] = {"episodes": len(sel),
                        **{f: float(np.mean([r[f] for r in sel])) for f in FEATURES}}
    return out


def markdown(results: dict) -> str:
    lines = ["# Commands sent to the walking Go1s, by outcome", "",
             "Means over the episodes of each outcome; the shares are of decisions × robots.", "",
             "| scenario | method | outcome | episodes | v_y at limit | ω at limit | mean \\|Δω\\| "
             "| max \\|Δω\\| | max tilt rad |", "|---|---|---|---|---|---|---|---|---|"]
    for sc, by_method in results.items():
        for name, rows in by_method.items():
            for outcome, g in grouped(rows).items():
                lines.append(f"| {sc} | {name} | {outcome} | {g['episodes']} | "
                             f"{100 * g['vy_at_limit']:.0f} % | "
                             f"{100 * g['omega_at_limit']:.0f} % | "
                             f"{g['mean_domega']:.3f} | {g['max_domega']:.2f} | "
                             f"{g['max_tilt']:.2f} |")
    return "\n".join(lines) + "\n"


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenarios", nargs="+", default=["left", "forward"])
    ap.add_argument("--count", type=int, default=30)
    ap.add_argument("--out", default=OUT, help="folder for commands.json and commands.md")
    return ap


def main(argv: list[str] | None = None) -> None:
    args = parser().parse_args(argv)
    results = {sc: {name: walk(sc, mode, args.count) for name, mode in MODES.items()}
               for sc in args.scenarios}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "commands.json").write_text(json.dumps(results, indent=1) + "\n")
    (out / "commands.md").write_text(markdown(results))
    print(markdown(results))


if __name__ == "__main__":
    main()
