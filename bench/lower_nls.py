"""The DQCT lower level two ways: the QP (linearised collision rows, native backend) against
nonlinear least squares with exact signed-distance collision rows (theseus, ``lower=nls``).

    .venv/bin/python bench/lower_nls.py                       # (a) agreement, (b) solve time
    .venv/bin/python bench/lower_nls.py --runs qp=<run dir> nls=<run dir>   # + (c) training

(a) **Agreement.** States of the three scenarios' test maps after short random rollouts,
desired commands ``y ~ N(0, (1.5·scale)²)``; both lower levels solve the same (y, state).
Instances where no collision row is active in either solution ("free") must agree to
solver tolerance (same objective, same velocity rows); near walls the two differ by
design: the QP linearises the distance and keeps the control-barrier rate α = 0.5, the
NLS constrains the exact distance of the next pose (α = 1 by default). Reported there:
|Δz|, the tracking objective of each (lower = closer to the desired command), the exact
next-pose clearance of each, and the same with the NLS at the QP's α (the linearisation
alone).

(b) **Solve time per batch** at N ∈ {1, 64, 1024}: the builder plus the layer, both
detached (what acting costs) and with an implicit backward (what a PPO update in mode
``implicit`` costs), float64, one thread, the median of repeats, both in the same run.

(c) **Training** (``--runs``): the ``eval.json`` of finished ``examples/dqct.py`` runs
(e.g. ``lower=qp`` and ``lower=nls`` at the same budget and seed), set side by side.

Writes ``results/lower_nls/{results.json,README.md}`` (a markdown table per part).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bilevel import QPLayer  # noqa: E402
from blct import scenarios  # noqa: E402
from blct.config import SimParams  # noqa: E402
from blct.experiments.build import build_lower  # noqa: E402
from blct.lower.nls import (  # noqa: E402
    DQCTNLSLowerLevel,
    next_pose_distances,
    nls_context,
)
from blct.lower.qp import DQCTLowerLevel, constraint_rows  # noqa: E402
from blct.sim.simulator import DQCTSim  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
F64 = torch.float64


def nls_config() -> dict:
    from omegaconf import OmegaConf

    return OmegaConf.to_container(OmegaConf.load(ROOT / "configs" / "dqct" / "lower" / "nls.yaml"))


def states(n: int, scenario: str, steps: int, seed: int) -> tuple[DQCTSim, dict, dict]:
    """``n`` states of a scenario's test maps after ``steps`` random (QP-projected) steps,
    with both lower levels' contexts."""
    params = SimParams()
    sim = DQCTSim(scenarios.stack(scenarios.test_set(scenario)), n, params, seed=seed,
                  fixed_assignment=True, dtype=F64)
    _, qctx = sim.reset(seed=seed)
    g = torch.Generator().manual_seed(seed)
    lower, layer = DQCTLowerLevel(params), QPLayer("native", "detached")
    for _ in range(steps):
        y = torch.randn(n, 5, generator=g, dtype=F64) * sim.action_scale
        _, _, _, _, qctx, _ = sim.step(layer(lower(y, qctx))[0])
    walls, mask = sim.walls()
    return sim, qctx, nls_context(sim.state, walls, mask, params)


def tracking(W: torch.Tensor, z: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    return ((z - y) @ W.T).pow(2).sum(-1)


def clearance(ctx: dict, z: torch.Tensor, params: SimParams) -> torch.Tensor:
    d = next_pose_distances(ctx["state"], z, ctx["walls"], params)
    return torch.where(ctx["wall_valid"], d, torch.full_like(d, 1e9)).flatten(1).amin(1)


# ---------------------------------------------------------------------- (a) agreement
def agreement(n: int, seed: int, steps: int = 25) -> dict:
    cfg = nls_config()
    out = {}
    for k, scen in enumerate(scenarios.SCENARIOS):
        sim, qctx, nctx = states(n, scen, steps=steps, seed=seed + k)
        p = sim.params
        y = 1.5 * torch.randn(n, 5, generator=torch.Generator().manual_seed(seed + 10 + k),
                              dtype=F64) * sim.action_scale
        qp_lower = DQCTLowerLevel(p)
        z_qp, i_qp = QPLayer("native", "detached")(qp_lower(y, qctx))
        builder, layer = build_lower({**cfg, "gradient": "detached"}, p)
        z_n, i_n = layer(builder(y, nctx))
        half = DQCTNLSLowerLevel(p, alpha=p.lower.alpha)
        z_h, i_h = layer(half(y, nctx))
        coll_qp = i_qp.active[:, 14:].any(1)
        coll_n = i_n.active[:, 14:].any(1)
        free = ~coll_qp & ~coll_n
        near = ~free
        dz = (z_n - z_qp).abs().amax(1)
        dz_h = (z_h - z_qp).abs().amax(1)
        W = qp_lower.W
        t_qp, t_n = tracking(W, z_qp, y), tracking(W, z_n, y)
        c_qp, c_n, c_h = (clearance(nctx, z, p) for z in (z_qp, z_n, z_h))
        rec = {
            "instances": n, "free": int(free.sum()), "near": int(near.sum()),
            "free_max_abs_dz": float(dz[free].max()) if free.any() else float("nan"),
            "free_median_abs_dz": float(dz[free].median()) if free.any() else float("nan"),
            "near_median_abs_dz": float(dz[near].median()) if near.any() else float("nan"),
            "near_max_abs_dz": float(dz[near].max()) if near.any() else float("nan"),
            "near_median_abs_dz_nls_alpha_qp": float(dz_h[near].median()) if near.any()
            else float("nan"),
            "near_tracking_qp": float(t_qp[near].mean()),
            "near_tracking_nls": float(t_n[near].mean()),
            "near_frac_nls_tracks_better": float((t_n[near] < t_qp[near] - 1e-9).double().mean()),
            "min_next_clearance_qp": float(c_qp.min()),
            "min_next_clearance_nls": float(c_n.min()),
            "min_next_clearance_nls_alpha_qp": float(c_h.min()),
            "nls_status": i_n.counts(), "qp_status": i_qp.counts(),
        }
        out[scen] = rec
        print(f"[agreement] {scen}: {json.dumps(rec)}", flush=True)
    return out


# ---------------------------------------------------------------------- (b) timing
def _median_time(fn, reps: int) -> float:
    fn()  # warm-up (theseus / numba first calls)
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def _cases(sim: DQCTSim, qctx: dict, nctx: dict, y0: torch.Tensor, cfg: dict) -> dict:
    """The timed callables of one batch (names → zero-argument functions)."""
    p = sim.params
    qp_lower = DQCTLowerLevel(p)
    nb, nl_det = build_lower({**cfg, "gradient": "detached"}, p)
    _, nl_imp = build_lower({**cfg, "gradient": "implicit", "backward": "implicit"}, p)
    qp_det, qp_imp = QPLayer("native", "detached"), QPLayer("native", "implicit")
    walls, mask = sim.walls()

    def qp_bwd():
        y = y0.clone().requires_grad_()
        qp_imp(qp_lower(y, qctx))[0].sum().backward()

    def nls_bwd():
        y = y0.clone().requires_grad_()
        nl_imp(nb(y, nctx))[0].sum().backward()

    return {
        "qp_solve_s": lambda: qp_det(qp_lower(y0, qctx)),
        "nls_solve_s": lambda: nl_det(nb(y0, nctx)),
        "qp_solve_backward_s": qp_bwd,
        "nls_solve_backward_s": nls_bwd,
        "qp_context_s": lambda: constraint_rows(sim.state, walls, mask, p),
        "nls_context_s": lambda: nls_context(sim.state, walls, mask, p),
        "_nls_info": lambda: nl_det(nb(y0, nctx))[1],
    }


def timing(sizes: list[int], seed: int, reps: dict[int, int]) -> dict:
    cfg = nls_config()
    out = {}
    for N in sizes:
        sim, qctx, nctx = states(N, "left", steps=20, seed=seed)
        y0 = 1.0 * torch.randn(N, 5, generator=torch.Generator().manual_seed(seed + 1),
                               dtype=F64) * sim.action_scale
        cases = _cases(sim, qctx, nctx, y0, cfg)
        r = reps.get(N, 3)
        rec = {name: _median_time(fn, r) for name, fn in cases.items()
               if not name.startswith("_")}
        info = cases["_nls_info"]()
        rec["nls_iterations_mean"] = float(info.iterations.double().mean())
        rec["nls_status"] = info.counts()
        rec["ratio_solve"] = rec["nls_solve_s"] / rec["qp_solve_s"]
        rec["ratio_solve_backward"] = rec["nls_solve_backward_s"] / rec["qp_solve_backward_s"]
        rec["repeats"] = r
        out[str(N)] = rec
        print(f"[timing] N={N}: {json.dumps(rec)}", flush=True)
    return out


# ---------------------------------------------------------------------- (c) training
def training(runs: dict[str, str]) -> dict:
    out = {}
    for label, run in runs.items():
        run = Path(run)
        ev = json.loads((run / "eval.json").read_text())
        cfg = (run / "config.yaml").read_text() if (run / "config.yaml").exists() else ""
        metrics = run / "metrics.csv"
        wall = steps = float("nan")
        if metrics.exists():
            import csv

            rows = list(csv.DictReader(metrics.open()))
            if rows:
                wall = float(rows[-1].get("wall_time_s", "nan") or "nan")
                steps = float(rows[-1].get("steps", "nan") or "nan")
        out[label] = {k: ev[k] for k in ("instances", "success_rate", "collision_rate",
                                         "timeout_rate", "execution_time_s", "path_length_m",
                                         "planning_time_per_decision_s")}
        out[label].update(run=str(run), train_wall_time_s=wall, steps=steps,
                          config_has_nls="name: nls" in cfg)
    return out


# ---------------------------------------------------------------------- report
def markdown(res: dict) -> str:
    lines = ["# DQCT lower level: QP (linearised collision rows) vs NLS (exact signed "
             "distances, theseus)", "", "Generated by `bench/lower_nls.py`; raw numbers in "
             "`results.json`.", ""]
    if "agreement" in res:
        lines += ["## (a) Agreement", "",
                  "| scenario | free / near | max \\|Δz\\| free | median \\|Δz\\| near (α = 1 / "
                  "α = 0.5) | tracking error near QP → NLS | NLS tracks better near | min "
                  "next-pose clearance QP / NLS / NLS α = 0.5 (m) |",
                  "|---|---|---|---|---|---|---|"]
        for scen, r in res["agreement"].items():
            lines.append(
                f"| {scen} | {r['free']} / {r['near']} | {r['free_max_abs_dz']:.1e} | "
                f"{r['near_median_abs_dz']:.3f} / {r['near_median_abs_dz_nls_alpha_qp']:.3f} | "
                f"{r['near_tracking_qp']:.3f} → {r['near_tracking_nls']:.3f} | "
                f"{100 * r['near_frac_nls_tracks_better']:.0f} % | "
                f"{r['min_next_clearance_qp']:.4f} / {r['min_next_clearance_nls']:.4f} / "
                f"{r['min_next_clearance_nls_alpha_qp']:.4f} |")
        lines.append("")
    if "timing" in res:
        lines += ["## (b) Solve time per batch (float64, 1 thread, median)", "",
                  "| N | QP solve | NLS solve | ratio | QP solve + backward | NLS solve + "
                  "backward | ratio | NLS iterations / instance |",
                  "|---:|---:|---:|---:|---:|---:|---:|---:|"]
        for N, r in res["timing"].items():
            lines.append(
                f"| {N} | {1e3 * r['qp_solve_s']:.2f} ms | {1e3 * r['nls_solve_s']:.1f} ms | "
                f"{r['ratio_solve']:.0f}× | {1e3 * r['qp_solve_backward_s']:.2f} ms | "
                f"{1e3 * r['nls_solve_backward_s']:.1f} ms | {r['ratio_solve_backward']:.0f}× | "
                f"{r['nls_iterations_mean']:.1f} |")
        lines.append("")
    if "training" in res:
        lines += ["## (c) Training (same budget; 100 held-out test instances)", "",
                  "| lower level | test success | collisions | timeouts | execution time (s) | "
                  "path length (m) | planning / decision (ms) | training wall time "
                  "(with validation) |",
                  "|---|---|---|---|---|---|---|---|"]
        for label, r in res["training"].items():
            lines.append(
                f"| {label} | {100 * r['success_rate']:.0f} % | "
                f"{100 * r['collision_rate']:.0f} % | {100 * r['timeout_rate']:.0f} % | "
                f"{r['execution_time_s']:.2f} | {r['path_length_m']:.2f} | "
                f"{1e3 * r['planning_time_per_decision_s']:.2f} | "
                f"{r['train_wall_time_s'] / 60:.1f} min ({r['steps']:.0f} steps) |")
        lines.append("")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=str(ROOT / "results" / "lower_nls"))
    ap.add_argument("--instances", type=int, default=100, help="(a) per scenario")
    ap.add_argument("--sizes", type=int, nargs="+", default=[1, 64, 1024])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--skip", nargs="*", default=[], choices=["agreement", "timing"])
    ap.add_argument("--runs", nargs="*", default=[], metavar="LABEL=RUN_DIR",
                    help="(c) finished examples/dqct.py run folders to tabulate")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "results.json"
    res = json.loads(path.read_text()) if path.exists() else {}
    if "agreement" not in args.skip:
        res["agreement"] = agreement(args.instances, args.seed)
    if "timing" not in args.skip:
        res["timing"] = timing(args.sizes, args.seed, {1: 30, 64: 10, 1024: 3})
    if args.runs:
        res["training"] = training(dict(r.split("=", 1) for r in args.runs))
    res["threads"] = torch.get_num_threads()
    path.write_text(json.dumps(res, indent=2))
    (out / "README.md").write_text(markdown(res))
    print(markdown(res))


if __name__ == "__main__":
    main()
