"""Where along the course forward's go1 execution time goes, what the QP does there, and
the projection-residual penalty tried against it (issue 11's "≤ 10 % over the ideal world").

Part 1 (default checkpoints ``runs/readme/<s>-detached|none``, and BLCT's default until
2026-12-22, ``lower.projection_coef=0``, the ablation's seed-0 run
``multirun/abl800/<s>-qp-detached-seed0``; standard split, the PPO policy itself): for
each instance the time at which the payload's geodesic distance to the goal first falls
to 75 / 50 / 25 / 0 % of its start value, in the ideal world and under go1 (noise seeds
0–2); the time go1 has lost by then, over the instances both worlds solve; and, for
BLCT, what the QP does in each stretch: ``|z − μ|`` (how far the lower level moves the
policy's command, m/s or rad/s in the 5-vector), the share of decisions it moves by more
than 0.05, and the mean step-to-step change of the linear command.

Part 2: forward trained with ``lower.projection_coef`` (the penalty ``c·‖z*(μ) − μ‖²``
that pulls the policy's command into the feasible set, against "action aliasing") at
c = 0.1 (the default since 2026-12-22) and 0.3, five seeds each, against c = 0 (the
default before; the 800k gradient-mode ablation's five ``detached`` runs,
``multirun/abl800``): execution time ideal → go1 and hard/go1 success, all
evaluated here the same way (``blct.experiments.robustness.evaluate_world``, noise seeds
0–2).

    nice .venv/bin/python bench/exec_time_where.py   # ≈ 6 min, into results/robustness/exec_time
    # part 2's runs (≈ 1.5 min each), c in 0.1 0.3, k in 0 1 2 3 4:
    python examples/dqct.py +scenario=forward seed=<k> lower.projection_coef=<c> \\
        eval.enabled=false hydra.run.dir=multirun/projection_coef/forward-pc<c>-seed<k>

Writes ``where.json`` and ``where.md`` into ``--out``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

import numpy as np
import torch
from exec_time import seed_cells  # bench/exec_time.py (the script's folder is on sys.path)

from blct import scenarios
from blct.config import world_params
from blct.experiments.evaluate import evaluate
from blct.experiments.methods import _policy, method_factory
from blct.experiments.robustness import evaluate_world
from blct.model.locomotion import preset
from blct.sim.observation import DIST, GOAL_SCALE

#: where the records go (relative to the working directory, the repository root)
OUT = "results/robustness/exec_time"
#: label -> (method, checkpoint): the default runs, and BLCT's default until 2026-12-22
#: (``projection_coef`` 0; the ablation's seed-0 run, the same training)
RUNS = {"BLCT": ("blct", "runs/readme/{s}-detached/checkpoints/best.pt"),
        "BLCT, c = 0": ("blct", "multirun/abl800/{s}-qp-detached-seed0/checkpoints/best.pt"),
        "RL": ("rl", "runs/readme/{s}-none/checkpoints/best.pt")}
FRACTIONS = (0.75, 0.5, 0.25)  # of the start's geodesic distance; 0 = the goal
NOISE_SEEDS = (0, 1, 2)
MOVED = 0.05  # |z − μ| above which a decision counts as moved by the QP
COEFS = {0.0: "multirun/abl800/forward-qp-detached-seed{k}",
         0.1: "multirun/projection_coef/forward-pc0.1-seed{k}",
         0.3: "multirun/projection_coef/forward-pc0.3-seed{k}"}


def trace(method: str, scenario: str, checkpoint: str, world: str, seed: int) -> dict:
    """One deterministic episode per standard test instance; per step the geodesic
    distance and (BLCT) the policy's command μ and the projected z."""
    ppo, trained, _ = _policy(method, scenario, checkpoint)
    params = world_params(trained, preset(world))
    dist, mu_rows, z_rows = [], [], []

    def controller(obs, context):
        dist.append(obs[:, DIST] * GOAL_SCALE)
        if method == "rl":
            return ppo.predict(obs, context)
        _, mu, _ = ppo.policy.mean(ppo.normalize_obs(obs), context)
        z, _ = ppo.policy.project(mu, context)
        mu_rows.append(mu)
        z_rows.append(z)
        return z

    res = evaluate(controller, scenario, params, seed=seed)
    d = torch.stack(dist).double().numpy()  # (T, I)
    steps = np.rint(res.execution_time / params.dt).astype(int)
    alive = np.arange(d.shape[0])[:, None] < steps[None]  # every episode ends (time limit)
    reach = {}
    for f in FRACTIONS:
        hit = d <= f * d[0][None]
        reach[f] = np.where(hit.any(0), hit.argmax(0) * params.dt, np.nan)
    reach[0.0] = np.where(res.success, res.execution_time, np.nan)
    out = {"reach": reach, "success": res.success, "dist": d, "alive": alive}
    if z_rows:
        out["mu"] = torch.stack(mu_rows).double().numpy()
        out["z"] = torch.stack(z_rows).double().numpy()
    return out


def stretches(tr: dict) -> list[dict]:
    """The QP's share in each stretch between two fractions of the start distance."""
    d, alive, mu, z = tr["dist"], tr["alive"], tr["mu"], tr["z"]
    frac = d / d[0][None]
    moved = np.linalg.norm(z - mu, axis=-1)
    dz = np.zeros_like(moved)
    dz[1:] = np.linalg.norm(z[1:, :, :2] - z[:-1, :, :2], axis=-1)
    rows, hi = [], np.inf
    for lo in (*FRACTIONS, -np.inf):
        m = alive & (frac < hi) & (frac >= lo)
        rows.append({"moved": float(moved[m].mean()),
                     "moved_share": float((moved[m] > MOVED).mean()),
                     "command_change": float(dz[m].mean())})
        hi = lo
    return rows


def part1(scenarios_: list[str]) -> dict:
    out: dict = {}
    for sc in scenarios_:
        for label, (method, pattern) in RUNS.items():
            ckpt = pattern.format(s=sc)
            ideal = trace(method, sc, ckpt, "ideal", 0)
            go1 = [trace(method, sc, ckpt, "go1", s) for s in NOISE_SEEDS]
            lost = {}
            for f in (*FRACTIONS, 0.0):
                both = [g["reach"][f] - ideal["reach"][f] for g in go1]
                ok = [ideal["success"] & g["success"] for g in go1]
                lost[f] = float(np.nanmean(np.concatenate([b[o] for b, o in zip(both, ok)])))
            row: dict = {"ideal_s": float(np.nanmean(ideal["reach"][0.0])), "lost_s": lost}
            if method == "blct":
                row["qp"] = {"ideal": stretches(ideal), "go1": stretches(go1[0])}
            out.setdefault(sc, {})[label] = row
            print(sc, label, row["ideal_s"], lost, flush=True)
    return out


def part2() -> dict:
    out: dict = {}
    layouts = {split: scenarios.test_set("forward", split=split) for split in ("standard", "hard")}
    for coef, pattern in COEFS.items():
        seeds = []
        for k in range(5):
            ckpt = Path(pattern.format(k=k)) / "checkpoints" / "best.pt"
            if not ckpt.exists():
                print(f"missing {ckpt}: part 2 skips c = {coef}", file=sys.stderr)
                seeds = []
                break
            rep = {}
            for split, world in (("standard", "ideal"), ("standard", "go1"), ("hard", "go1")):
                make, info = method_factory("blct", "forward", layouts[split], str(ckpt))
                rep[split, world], _ = evaluate_world(
                    make, "forward", info["params"], preset(world), NOISE_SEEDS, layouts[split],
                    info["context"])
            ideal_s = rep["standard", "ideal"]["execution_time_s"]
            go1_s = rep["standard", "go1"]["execution_time_s"]
            seeds.append({"seed": k, "ideal_s": ideal_s, "go1_s": go1_s,
                          "loss": go1_s / ideal_s - 1,
                          "standard_go1_success": rep["standard", "go1"]["success_rate"],
                          "hard_go1_success": rep["hard", "go1"]["success_rate"],
                          "hard_go1_collision": rep["hard", "go1"]["collision_rate"]})
            print(coef, seeds[-1], flush=True)
        if seeds:
            out[str(coef)] = seeds
    return out


def markdown(res: dict, coefs: dict) -> str:
    lines = ["# Where forward's go1 execution time goes, and the projection penalty", "",
             "Time lost to go1 (s) by the point the payload has covered 25 / 50 / 75 / 100 % "
             "of its start's geodesic distance (standard split, noise seeds 0–2, instances both "
             "worlds solve).", "",
             "| scenario | method | ideal s | 25 % | 50 % | 75 % | goal |",
             "|---|---|---|---|---|---|---|"]
    for sc, by_method in res.items():
        for label, row in by_method.items():
            lost = row["lost_s"]
            lines.append(f"| {sc} | {label} | {row['ideal_s']:.3f} | "
                         + " | ".join(f"{lost[f]:.3f}" for f in (*FRACTIONS, 0.0)) + " |")
    lines += ["", "What BLCT's QP does per stretch of the course (ideal / go1 noise seed 0): "
              f"|z − μ|, share of decisions moved > {MOVED}, mean |Δz| of the linear command.",
              "", "| scenario | BLCT | stretch | |z − μ| | moved | |Δz_lin| |",
              "|---|---|---|---|---|---|"]
    names = ("0–25 %", "25–50 %", "50–75 %", "75–100 %")
    for sc, by_method in res.items():
        for label, row in by_method.items():
            if "qp" not in row:
                continue
            for i, name in enumerate(names):
                a, b = row["qp"]["ideal"][i], row["qp"]["go1"][i]
                lines.append(f"| {sc} | {label} | {name} | {a['moved']:.3f} / {b['moved']:.3f} | "
                             f"{a['moved_share']:.2f} / {b['moved_share']:.2f} | "
                             f"{a['command_change']:.3f} / {b['command_change']:.3f} |")
    if coefs:
        lines += ["", "## forward trained with the projection penalty, five seeds", "",
                  "| projection_coef | ideal s | go1 s | loss per seed | median | mean | "
                  "hard/go1 success % per seed | mean |", "|---|---|---|---|---|---|---|---|"]
        for coef, seeds in coefs.items():
            c = seed_cells(seeds)
            lines.append(
                f"| {coef} | {statistics.mean(s['ideal_s'] for s in seeds):.3f} | "
                f"{statistics.mean(s['go1_s'] for s in seeds):.3f} | {c['loss']} | "
                f"{c['median']} | {c['mean']} | {c['hard']} | {c['hard_mean']} |")
    lines.append("")
    return "\n".join(lines)


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenarios", nargs="+", default=["forward", "left"],
                    choices=scenarios.SCENARIOS)
    ap.add_argument("--out", default=OUT, help="folder for where.json and where.md")
    return ap


def main(argv: list[str] | None = None) -> None:
    args = parser().parse_args(argv)
    torch.set_num_threads(1)
    res = part1(args.scenarios)
    coefs = part2()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "where.json").write_text(json.dumps({"lost_and_qp": res, "projection_coef": coefs},
                                               indent=1, default=str) + "\n")
    (out / "where.md").write_text(markdown(res, coefs))
    print(markdown(res, coefs))


if __name__ == "__main__":
    main()
