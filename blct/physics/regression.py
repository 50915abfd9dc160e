"""Do both worlds model the same team? The kinematic simulator against the planar MuJoCo
world with stiff, near-ideal actuators, instance by instance.

:func:`compare_worlds` runs one method on the same instances twice — in
:class:`blct.sim.simulator.DQCTSim` with ``locomotion=ideal``
(:func:`blct.experiments.evaluate.evaluate`) and in
the planar world (:class:`blct.physics.world.PlanarTeams`, default the ``ideal``
actuators: 0.1 ms lag, no effective force limit) — with the *same* controller object
built by :func:`blct.experiments.methods.method_factory` (``onboard=True``), and reports per
instance whether the outcome (success / collision / timeout) agrees and how far the
payload's trajectories drift apart over the steps both episodes ran (position, m;
heading, rad). What remains is the actuators' 0.1 ms lag (≈ v·τ < 0.1 mm behind), float32
rounding in the kinematic simulator, and MuJoCo's contact test at every substep against
the kinematic end-of-step overlap test, which can flip an episode that grazes a wall. A
learned policy amplifies millimetres where its decision branches (which robot leads
into a neck): there two episodes with the same outcome can part by decimetres.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from blct import scenarios
from blct.physics.model import PlanarParams


def _outcome(r: Any) -> np.ndarray:
    return np.where(r.success, 0, np.where(r.collision, 1, 2))


def compare_worlds(method: str, scenario: str, layouts: Sequence[scenarios.Layout],
                   checkpoint: str | Path | None = None,
                   planar: PlanarParams | None = None,
                   lower_world: str | None = "ideal") -> dict[str, Any]:
    """Per-instance agreement of the two worlds (module docstring): ``same_outcome``
    ``(I,)`` bool, ``max_position_error`` / ``max_heading_error`` ``(I,)``, the outcomes
    (0 success, 1 collision, 2 timeout) of each world, and their rates.

    ``lower_world``: the locomotion preset a learned method's robust lower level assumes
    (:meth:`blct.controller.Controller.load`'s ``world``); default ``ideal``, the world both sides
    simulate. ``None`` keeps the checkpoint's own (its training world, go1 by default):
    a controller predicting a 0.25 s lag on exact actuators times out at necks more often
    (forward, ε = 10: 92 % success in either world), and marginal episodes flip."""
    import torch

    from blct.experiments.evaluate import evaluate
    from blct.experiments.methods import method_factory
    from blct.model.locomotion import LocomotionParams
    from blct.physics.world import PlanarTeams
    from blct.worlds import run_episodes

    layouts = list(layouts)
    planar = planar or PlanarParams.preset("ideal")
    make, info = method_factory(method, scenario, layouts, checkpoint, onboard=True,
                                lower_world=lower_world)
    params = dataclasses.replace(info["params"], locomotion=LocomotionParams())
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        kin = evaluate(make(), scenario, params, instances=layouts, record=True,
                       context=info["context"])
        mj = run_episodes(PlanarTeams(layouts, params, planar, info["context"]), make(),
                          scenario, record=True)
    finally:
        torch.set_num_threads(threads)
    pos = np.zeros(len(layouts))
    head = np.zeros(len(layouts))
    for i, (a, b) in enumerate(zip(kin.trajectories, mj.trajectories)):
        a = a[:-1]  # the kinematic poses up to its last decision, the MuJoCo ones to its end
        n = min(len(a), len(b))
        pos[i] = np.linalg.norm(a[:n, :2] - b[:n, :2], axis=-1).max()
        d = np.angle(np.exp(1j * (a[:n, 2:5] - b[:n, 2:5])))
        head[i] = np.abs(d).max()
    ko, mo = _outcome(kin), _outcome(mj)
    return {"same_outcome": ko == mo, "kinematic": ko, "mujoco": mo,
            "max_position_error": pos, "max_heading_error": head,
            "agreement": float((ko == mo).mean()),
            "kinematic_success": float(kin.success.mean()),
            "mujoco_success": float(mj.success.mean())}


def main(argv: list[str] | None = None) -> int:
    """``python -m blct.physics.regression``: the agreement of both worlds on whole test
    sets, per method and scenario (a Markdown table; ``--out`` also writes the JSON)."""
    import argparse
    import json

    from blct.experiments.methods import METHODS
    from blct.experiments.paper import DEFAULT_CHECKPOINTS

    ap = argparse.ArgumentParser(description=main.__doc__)
    ap.add_argument("--scenarios", nargs="+", default=["left", "forward", "right"],
                    choices=scenarios.SCENARIOS)
    ap.add_argument("--methods", nargs="+", default=["astar", "rl", "blct"], choices=METHODS)
    ap.add_argument("--instances", type=int, default=None)
    ap.add_argument("--out", default=None, help="JSON path for the per-instance figures")
    ap.add_argument("--lower-world", default="ideal",
                    help="locomotion preset the learned methods' robust lower level assumes "
                         "(default ideal, the simulated world; 'own': the checkpoint's)")
    args = ap.parse_args(argv)
    lower_world = None if args.lower_world == "own" else args.lower_world
    rows: list[str] = []
    report: dict[str, Any] = {}
    for s in args.scenarios:
        layouts = scenarios.test_set(s)[: args.instances]
        for m in args.methods:
            r = compare_worlds(m, s, layouts, DEFAULT_CHECKPOINTS.get(m, {}).get(s),
                               lower_world=lower_world)
            e = r["max_position_error"]
            rep = {"agreement": r["agreement"], "kinematic_success": r["kinematic_success"],
                   "mujoco_success": r["mujoco_success"],
                   "median_max_position_error_m": float(np.median(e)),
                   "share_within_1cm": float((e < 0.01).mean()),
                   "differing_instances": np.nonzero(~r["same_outcome"])[0].tolist(),
                   "per_instance": {k: np.asarray(r[k]).round(6).tolist() for k in (
                       "kinematic", "mujoco", "max_position_error", "max_heading_error")}}
            report.setdefault(s, {})[m] = rep
            rows.append(f"| {s} | {m} | {100 * rep['agreement']:.0f}% | "
                        f"{100 * rep['kinematic_success']:.0f}% / "
                        f"{100 * rep['mujoco_success']:.0f}% | "
                        f"{1000 * rep['median_max_position_error_m']:.2f} | "
                        f"{100 * rep['share_within_1cm']:.0f}% | "
                        f"{rep['differing_instances'] or '—'} |")
            print(rows[-1], flush=True)
    table = ("| scenario | method | same outcome | success kinematic / MuJoCo | median max "
             "payload gap mm | within 1 cm | differing |\n|---|---|---|---|---|---|---|\n"
             + "\n".join(rows) + "\n")
    print(table)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps({"table": table, "lower_world": args.lower_world,
                                              "results": report}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
