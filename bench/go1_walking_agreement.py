"""Instance by instance: the kinematic go1_walking world against the walking world.

Reads ``--folder``'s (``results/robustness/go1_walking``) ``summary.json`` and
``per_instance.json`` (``examples/robustness.py``: the kinematic worlds) and, when present,
``footprint.json`` (``bench/go1_walking_footprint.py``: the same go1_walking episodes
judged with wider robot boxes), and the walking world's per-instance outcomes
(``results/compare/mujoco_walking/per_instance/<scenario>-<method>.json``); writes
``agreement.md`` and ``agreement.json`` into the folder (``--out`` elsewhere).

    .venv/bin/python bench/go1_walking_agreement.py   # results/robustness/go1_walking

Per scenario and method, over the 100 standard instances × the noise seeds: the kinematic
failure rate beside the walking one, how many of the walking failures the kinematic world
also fails (``caught``: the share of (walking failure, seed) pairs failed kinematically),
how many kinematic failures walking also fails (``confirmed``), and the share of
(instance, seed) pairs with the same success / failure verdict (``agree``).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

#: defaults, relative to the working directory (the repository root)
FOLDER = "results/robustness/go1_walking"
WALKING = "results/compare/mujoco_walking/per_instance"
WALKING_BEFORE = "results/physics/walking"
SCENARIOS = ("left", "forward", "right")
METHODS = ("blct", "rl", "astar", "rrtstar")
NAMES = {"blct": "BLCT", "rl": "RL", "astar": "A*", "rrtstar": "RRT*"}


def walking(sc: str, m: str, folder: Path) -> np.ndarray | None:
    f = folder / f"{sc}-{m}.json"
    if not f.exists():
        return None
    return np.array([r["outcome"] for r in json.loads(f.read_text())["per_instance"]])


def compare(kin_ok: np.ndarray, walk: np.ndarray) -> dict[str, float]:
    """``kin_ok (seeds, I)`` bool against the walking outcomes ``(I,)``."""
    w_ok = walk == "success"
    out = {"kinematic_fail": float((~kin_ok).mean()), "walking_fail": float((~w_ok).mean()),
           "agree": float((kin_ok == w_ok[None]).mean())}
    out["caught"] = float((~kin_ok[:, ~w_ok]).mean()) if (~w_ok).any() else float("nan")
    kf = ~kin_ok
    out["confirmed"] = (float((kf & ~w_ok[None]).sum() / kf.sum()) if kf.any()
                        else float("nan"))
    out["walking_fail_instances"] = int((~w_ok).sum())
    coll = walk == "collision"
    out["walking_collisions_caught"] = (float((~kin_ok[:, coll]).mean()) if coll.any()
                                        else float("nan"))
    pk, pw = kin_ok.mean(), w_ok.mean()  # same verdict of independent verdicts at these rates
    out["chance_agree"] = float(pk * pw + (1 - pk) * (1 - pw))
    return out


def walking_reference(sc: str, m: str, folder: Path, before: Path) -> float | None:
    """Same verdict of the two walking runs of this method (2026-12-20,
    results/physics/walking, and 2026-12-21, results/compare/mujoco_walking), each with its
    own training of the same default command."""
    mode = {"blct": "detached", "rl": "none"}.get(m)
    f = before / f"{sc}-{mode}.json"
    walk = walking(sc, m, folder)
    if mode is None or walk is None or not f.exists():
        return None
    old = np.array([r["outcome"] for r in json.loads(f.read_text())["per_instance"]])
    return float(np.mean((old == "success") == (walk == "success")))


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--folder", default=FOLDER,
                    help="the go1_walking sweep (summary.json, per_instance.json, footprint.json)")
    ap.add_argument("--walking", default=WALKING, help="the walking world's per-instance files")
    ap.add_argument("--walking-before", default=WALKING_BEFORE,
                    help="an earlier walking run of the same commands (walking vs walking)")
    ap.add_argument("--out", default=None, help="where agreement.md|json go (default --folder)")
    return ap


def main(argv: list[str] | None = None) -> None:
    args = parser().parse_args(argv)
    here, walk_dir, before = Path(args.folder), Path(args.walking), Path(args.walking_before)
    out = Path(args.out) if args.out else here
    summary = json.loads((here / "summary.json").read_text())["results"]
    per_instance = json.loads((here / "per_instance.json").read_text())
    fp_path = here / "footprint.json"
    footprint = json.loads(fp_path.read_text())["results"] if fp_path.exists() else {}
    table: dict = {}
    lines = ["| scenario | method | walking success / collision / fall | kinematic go1 success "
             "(collision) | go1_walking success (collision) | walking failures caught | "
             "kinematic failures confirmed | same verdict |",
             "|---|---|---|---|---|---|---|---|"]
    wide_lines = ["| scenario | method | walking success | go1_walking box 0.30 | 0.35 | 0.40 | "
                  "failures caught 0.30 / 0.35 / 0.40 | walking collisions caught | "
                  "same verdict 0.30 / 0.35 / 0.40 (chance at 0.40) | walking vs walking |",
                  "|---|---|---|---|---|---|---|---|---|---|"]
    for sc in SCENARIOS:
        for m in METHODS:
            walk = walking(sc, m, walk_dir)
            cell = summary.get(sc, {}).get("standard", {}).get(m)
            if walk is None or cell is None:
                continue
            rep = cell["go1_walking"]
            rows = per_instance[sc]["standard"][m]["go1_walking"]
            kin_ok = np.array(rows["success"], dtype=bool)
            c = compare(kin_ok, walk)
            g1 = cell["go1"]
            table.setdefault(sc, {})[m] = {
                "walking": {k: float(np.mean(walk == k)) for k in ("success", "collision",
                                                                  "fall", "timeout")},
                "go1": {"success": g1["success_rate"], "collision": g1["collision_rate"]},
                "go1_walking": {"success": rep["success_rate"],
                                "collision": rep["collision_rate"], **c}}
            wk = table[sc][m]["walking"]
            lines.append(
                f"| {sc} | {NAMES[m]} | {100 * wk['success']:.0f} / {100 * wk['collision']:.0f}"
                f" / {100 * wk['fall']:.0f} % | {100 * g1['success_rate']:.1f} "
                f"({100 * g1['collision_rate']:.1f}) | {100 * rep['success_rate']:.1f} "
                f"({100 * rep['collision_rate']:.1f}) | {100 * c['caught']:.0f} % of "
                f"{c['walking_fail_instances']} | {100 * c['confirmed']:.0f} % | "
                f"{100 * c['agree']:.0f} % |")
            fp = footprint.get(sc, {}).get(m)
            ref = walking_reference(sc, m, walk_dir, before)
            if fp is not None:
                per = fp["per_seed"]
                assert per["kinematic"] == [
                    ["success" if s else "collision" if k else "timeout"
                     for s, k in zip(ss, kk)]
                    for ss, kk in zip(rows["success"], rows["collision"])], (sc, m)
                wide = {"0.30": compare(np.array(per["kinematic"]) == "success", walk)}
                for key in per:
                    if key.startswith("width_"):
                        wide[key[6:]] = compare(np.array(per[key]) == "success", walk)
                table[sc][m]["footprint"] = wide
                ws = [wide[k] for k in ("0.30", "0.35", "0.40") if k in wide]
                wide_lines.append(
                    f"| {sc} | {NAMES[m]} | {100 * wk['success']:.0f} % | "
                    + " | ".join(f"{100 * (1 - x['kinematic_fail']):.1f} %" for x in ws)
                    + " | " + " / ".join(f"{100 * x['caught']:.0f}" for x in ws) + " % | "
                    + " / ".join(f"{100 * x['walking_collisions_caught']:.0f}" for x in ws)
                    + f" % of {int(np.sum(walk == 'collision'))} | "
                    + " / ".join(f"{100 * x['agree']:.0f}" for x in ws)
                    + f" % ({100 * ws[-1]['chance_agree']:.0f} %) | "
                    + (f"{100 * ref:.0f} % |" if ref is not None else "— |"))
                table[sc][m]["walking_vs_walking_same_verdict"] = ref
    text = ["# go1_walking (kinematic) against the walking world, instance by instance", "",
            "Standard split, 100 instances, kinematic worlds over noise seeds 0, 1, 2; "
            "walking: results/compare/mujoco_walking/per_instance (one run). Failure = "
            "anything but success (collision, fall, timeout). `caught`: share of the "
            "(walking-failed instance, seed) pairs the kinematic world fails too; "
            "`confirmed`: share of kinematic failures (instance, seed) that walking fails "
            "too; `same verdict`: share of (instance, seed) pairs with the same "
            "success/failure.", "", *lines, ""]
    if footprint:
        text += ["## Wider robot boxes, checked after the fact (footprint.py)", "",
                 "The same go1_walking episodes (the controllers plan with 0.30 m); a pose "
                 "whose robot box of the given width overlaps a wall ends the episode "
                 "as a collision. Success rates, then caught and same verdict per width; "
                 "`chance`: the same verdict two independent verdicts at these rates would "
                 "reach; `walking vs walking`: the same verdict of the two walking runs "
                 "(2026-12-20 and -21 trainings of the same command).",
                 "", *wide_lines, ""]
    out.mkdir(parents=True, exist_ok=True)
    (out / "agreement.md").write_text("\n".join(text))
    (out / "agreement.json").write_text(json.dumps(table, indent=1))
    print("\n".join(text))


if __name__ == "__main__":
    main()
