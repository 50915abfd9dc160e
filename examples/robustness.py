"""Robustness sweep: BLCT, RL, A*, RRT* under locomotion lag τ × noise σ (and drift/bias),
on each scenario's standard and hard test splits, over several noise seeds.

    python examples/robustness.py                                   # everything (tens of minutes)
    python examples/robustness.py --scenarios left --methods blct rl --instances 20 --seeds 0
    python examples/robustness.py --checkpoints blct.left=runs/x/checkpoints/best.pt

Writes into ``--out`` (default ``results/robustness``): ``table.md`` (success / collision /
timeout per preset), ``subsets.md`` (success per subset under go1), ``margins.md``
(minimum clearance, share of steps within 10 cm), ``heatmap_<grid>_<split>.png``,
``summary.json`` and ``per_instance.json``. Learned checkpoints default to
``blct.experiments.paper.DEFAULT_CHECKPOINTS`` and are trained first when missing.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from blct import scenarios
from blct.experiments.checkpoints import ensure_checkpoint, parse_checkpoint_items
from blct.experiments.paper import DEFAULT_CHECKPOINTS, METHODS, SCENARIO_ORDER
from blct.experiments.robustness import GRIDS, SIGMAS, TAUS, sweep
from blct.experiments.robustness_tables import write_all


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenarios", nargs="+", default=list(SCENARIO_ORDER),
                    choices=scenarios.SCENARIOS)
    ap.add_argument("--methods", nargs="+", default=list(METHODS),
                    choices=METHODS)
    ap.add_argument("--splits", nargs="+", default=["standard", "hard"])
    ap.add_argument("--taus", nargs="+", type=float, default=list(TAUS))
    ap.add_argument("--sigmas", nargs="+", type=float, default=list(SIGMAS))
    ap.add_argument("--grids", nargs="+", default=list(GRIDS), choices=GRIDS)
    ap.add_argument("--presets", nargs="+", default=["ideal", "go1", "go1_rough"])
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2],
                    help="noise seeds of every non-ideal world")
    ap.add_argument("--instances", type=compare_instances, default=None)
    ap.add_argument("--checkpoints", nargs="*", default=[],
                    help="method.scenario=path items (default: the compare defaults)")
    ap.add_argument("--no-train", action="store_true",
                    help="fail instead of training a missing checkpoint")
    ap.add_argument("--out", default="results/robustness")
    args = ap.parse_args(argv)
    if any(t < 0 for t in args.taus) or any(s < 0 for s in args.sigmas):
        ap.error("--taus and --sigmas must be >= 0")

    start = time.perf_counter()
    given = parse_checkpoint_items(args.checkpoints)
    checkpoints: dict[str, dict[str, str]] = {}
    for m in args.methods:
        if m not in ("rl", "blct"):
            continue
        for s in args.scenarios:
            path = {**DEFAULT_CHECKPOINTS.get(m, {}), **given.get(m, {})}.get(s)
            checkpoints.setdefault(m, {})[s] = str(
                ensure_checkpoint(m, s, path, train_missing=not args.no_train))
    results = sweep(args.scenarios, args.methods, checkpoints, args.taus, args.sigmas,
                    args.grids, args.presets, args.seeds, args.splits, args.instances)
    meta = {"command": " ".join(["python examples/robustness.py", *sys.argv[1:]]),
            "checkpoints": checkpoints, "seeds": args.seeds, "taus": args.taus,
            "sigmas": args.sigmas, "grids": args.grids, "presets": args.presets,
            "instances": args.instances or 100,
            "wall_time_s": round(time.perf_counter() - start, 1)}
    write_all(results, args.out, args.taus, args.sigmas, args.grids, args.presets, meta)
    print((Path(args.out) / "table.md").read_text())
    print(f"wall time {meta['wall_time_s']:.0f} s; wrote {args.out}/")
    return 0


def compare_instances(text: str) -> int:
    value = int(text)
    if not 1 <= value <= 100:
        raise argparse.ArgumentTypeError(f"must be in [1, 100], got {value}")
    return value


if __name__ == "__main__":
    sys.exit(main())
