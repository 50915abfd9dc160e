"""go1_walking without the sway fold: the white noise as measured (0.125 / 0.112 / 0.206),
the forward and yaw sway left out, against the preset (0.127 / 0.112 / 0.247); and
go1_walking with go1's acceleration limits (2 m/s², 4 rad/s² for 1, 1.5), or with go1's
lag (0.25 / 0.3 / 0.25 s), to see which part makes it harsher than go1 for BLCT.

    nice .venv/bin/python bench/go1_walking_sensitivity.py   # -> results/robustness/go1_walking

BLCT and RL, the default checkpoints, standard split, noise seeds 0, 1, 2; writes
``sensitivity.json`` into ``--out``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

from blct import scenarios
from blct.experiments.methods import method_factory
from blct.experiments.robustness import evaluate_world
from blct.model.locomotion import preset

#: where the record goes (relative to the working directory, the repository root)
OUT = "results/robustness/go1_walking"
RUNS = {"blct": "runs/readme/{s}-detached/checkpoints/best.pt",
        "rl": "runs/readme/{s}-none/checkpoints/best.pt"}
WORLDS = {"go1_walking": preset("go1_walking"),
          "go1_walking_unfolded": dataclasses.replace(preset("go1_walking"),
                                                      noise=(0.125, 0.112, 0.206)),
          "go1_walking_go1_accel": dataclasses.replace(preset("go1_walking"),
                                                       accel_max=preset("go1").accel_max),
          "go1_walking_go1_lag": dataclasses.replace(preset("go1_walking"),
                                                     tau=preset("go1").tau)}


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenarios", nargs="+", default=["left", "forward", "right"],
                    choices=scenarios.SCENARIOS)
    ap.add_argument("--out", default=OUT, help="folder for sensitivity.json")
    return ap


def main(argv: list[str] | None = None) -> None:
    args = parser().parse_args(argv)
    out: dict = {name: dataclasses.asdict(w) for name, w in WORLDS.items()}
    res: dict = {}
    for sc in args.scenarios:
        layouts = scenarios.test_set(sc)
        for m, ckpt in RUNS.items():
            make, info = method_factory(m, sc, layouts, ckpt.format(s=sc))
            for name, world in WORLDS.items():
                rep, _ = evaluate_world(make, sc, info["params"], world, (0, 1, 2), layouts,
                                        info["context"])
                res.setdefault(sc, {}).setdefault(m, {})[name] = {
                    "success": rep["success_rate"], "collision": rep["collision_rate"]}
                print(sc, m, name, res[sc][m][name], flush=True)
    folder = Path(args.out)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "sensitivity.json").write_text(json.dumps({"worlds": out, "results": res},
                                                        indent=1) + "\n")


if __name__ == "__main__":
    main()
