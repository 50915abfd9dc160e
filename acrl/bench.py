"""µs per projection: the layer at batch 1, 16 (the training batch) and 200 against cvxpy
per action, and cvxpy's solvers against each other — one process, the same (state,
action) pairs, wall and CPU time.

    python -m acrl.bench --task hc_o                    # a freshly initialised policy
    python -m acrl.bench --run runs/acrl_50k/hc_o/implicit/seed0 --out bench.json
    python -m acrl.bench runs/acrl_50k/hc_o/implicit/seed0 results/acrl/bench_hc_o.json

``--run`` samples a trained run's own policy (its checkpoint); without it the policy is a
fresh one of the default configuration (the samples then come from the first steps of
an untrained PPO, std 1, as at the start of training). Every layer call is what a
training step does: ``task.lower(y, w)`` builds the problem and the detached layer
solves it without autograd. One repetition times every batch size over all samples and
then cvxpy over all samples, so both see the same load; the figures are medians over
repetitions, wall (``perf_counter``) and CPU (``process_time``, the process's own time:
less sensitive to other jobs on the machine). The two-argument form (run folder, JSON
path) is the original comparison over several cvxpy solvers (:func:`bench`).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
import yaml

from .reference import compare
from .train import algo_of, build, make_layer, projection_samples

SOLVERS = ("CLARABEL", "OSQP", "SCS")
BATCHES = (1, 16, 200)


def bench(run_dir: Path, actions: int = 400) -> dict[str, object]:
    """The layer against Clarabel, OSQP and SCS per action on a trained run's samples."""
    torch.set_num_threads(1)
    cfg = yaml.safe_load((run_dir / "config.yaml").read_text())
    task, ppo, eval_env = build(cfg)
    blob = torch.load(run_dir / "checkpoints" / "last.pt", weights_only=True)
    ppo.load_state_dict(blob[algo_of(cfg)])
    y, ctx = projection_samples(ppo, eval_env, actions, int(cfg["eval"]["seed"]) + 7)
    layer = make_layer(task, "detached")
    out: dict[str, object] = {"run": str(run_dir), "task": task.name, "actions": actions,
                              "threads": 1}
    for solver in SOLVERS:
        out[solver] = compare(task, layer, y, ctx, solver=solver)
    ppo.env.close()
    eval_env.close()
    return out


def default_config(task: str, num_envs: int = 16) -> dict[str, Any]:
    """The default configuration (``configs/acrl``) for ``task`` with ``num_envs`` envs."""
    from hydra import compose, initialize_config_module
    from omegaconf import OmegaConf

    with initialize_config_module("acrl.conf", version_base=None):
        cfg = compose("acrl", overrides=[f"task={task}", f"num_envs={num_envs}"])
    plain = OmegaConf.to_container(cfg, resolve=False)
    assert isinstance(plain, dict)
    plain.pop("hydra", None)
    return plain  # type: ignore[return-value]


def samples(task_name: str | None, run_dir: Path | None, actions: int, seed: int = 0
            ) -> tuple[Any, torch.Tensor, torch.Tensor | None, str]:
    """(task, y, context, source): a run's policy samples, or a fresh policy's."""
    if run_dir is not None:
        cfg = yaml.safe_load((run_dir / "config.yaml").read_text())
    else:
        assert task_name is not None
        cfg = default_config(task_name)
    torch.manual_seed(seed)
    task, ppo, eval_env = build(cfg)
    source = "fresh policy (default config, untrained)"
    if run_dir is not None:
        blob = torch.load(run_dir / "checkpoints" / "last.pt", weights_only=True)
        ppo.load_state_dict(blob[algo_of(cfg)])
        source = str(run_dir)
    y, ctx = projection_samples(ppo, eval_env, actions, int(cfg["eval"]["seed"]) + 7)
    ppo.env.close()
    eval_env.close()
    return task, y, ctx, source


def _clock() -> tuple[int, int]:
    return time.perf_counter_ns(), time.process_time_ns()


def _since(start: tuple[int, int]) -> tuple[float, float]:
    wall, cpu = _clock()
    return (wall - start[0]) / 1e3, (cpu - start[1]) / 1e3  # µs


def _layer_sweep(task: Any, layer: Any, y: torch.Tensor, ctx: torch.Tensor | None,
                 batch: int) -> tuple[float, float, torch.Tensor]:
    """Project all K samples in calls of ``batch``: (wall µs, CPU µs, z)."""
    K = y.shape[0]
    out = []
    start = _clock()
    with torch.no_grad():
        for i in range(0, K - K % batch if K >= batch else K, batch):
            c = None if ctx is None else ctx[i : i + batch]
            z, _ = layer(task.lower(y[i : i + batch], c))
            out.append(z[:, : task.act_dim])
    wall, cpu = _since(start)
    return wall, cpu, torch.cat(out)


def timing(task: Any, y: torch.Tensor, ctx: torch.Tensor | None, repeats: int = 7,
           batches: tuple[int, ...] = BATCHES, solver: str = "CLARABEL",
           cvxpy_actions: int | None = None) -> dict[str, Any]:
    """Medians over ``repeats`` of µs per action (wall and CPU) of the layer at each batch
    size and of cvxpy per action, interleaved per repetition; their ratios; the largest
    difference between the layer's and cvxpy's solutions."""
    K = y.shape[0]
    for b in batches:
        if b > K:
            raise ValueError(f"batch {b} needs at least {b} samples, got {K}")
    Kc = K if cvxpy_actions is None else min(K, cvxpy_actions)
    layer = make_layer(task, "detached")
    prob, x, y_par, w_par = task.cvxpy_problem()
    y_np = y.detach().to(torch.float64).numpy()
    w_np = None if ctx is None else ctx.detach().to(torch.float64).numpy()

    def cvxpy_sweep() -> tuple[float, float, np.ndarray, dict[str, int]]:
        sols = np.full((Kc, task.act_dim), np.nan)
        statuses: dict[str, int] = {}
        start = _clock()
        for i in range(Kc):
            y_par.value = y_np[i]
            if w_par is not None:
                assert w_np is not None
                w_par.value = w_np[i]
            prob.solve(solver=solver)
            if x.value is not None:
                sols[i] = x.value
            statuses[prob.status] = statuses.get(prob.status, 0) + 1
        wall, cpu = _since(start)
        return wall, cpu, sols, statuses

    for b in batches:  # warm-up: compiled kernels, DPP compilation
        _layer_sweep(task, layer, y, ctx, b)
    cvxpy_sweep()
    per: dict[str, dict[str, list[float]]] = {
        k: {"wall": [], "cpu": []} for k in [*(f"layer_b{b}" for b in batches), "cvxpy"]}
    counts = {f"layer_b{b}": (K // b) * b for b in batches}
    z_all = statuses = sols = None
    for _ in range(repeats):
        for b in batches:
            wall, cpu, z = _layer_sweep(task, layer, y, ctx, b)
            per[f"layer_b{b}"]["wall"].append(wall / counts[f"layer_b{b}"])
            per[f"layer_b{b}"]["cpu"].append(cpu / counts[f"layer_b{b}"])
            if b == 1:
                z_all = z
        wall, cpu, sols, statuses = cvxpy_sweep()
        per["cvxpy"]["wall"].append(wall / Kc)
        per["cvxpy"]["cpu"].append(cpu / Kc)
    med = {k: {c: statistics.median(v) for c, v in d.items()} for k, d in per.items()}
    out: dict[str, Any] = {"actions": K, "cvxpy_actions": Kc, "repeats": repeats,
                           "cvxpy_solver": solver, "cvxpy_status": statuses,
                           "us_per_action": med}
    for b in batches:
        key = f"layer_b{b}"
        out[f"layer_b{b}_us_per_call"] = {c: med[key][c] * b for c in ("wall", "cpu")}
        out[f"cvxpy_over_layer_b{b}"] = {c: med["cvxpy"][c] / med[key][c]
                                         for c in ("wall", "cpu")}
    assert z_all is not None and sols is not None
    diff = np.abs(sols - z_all[:Kc].to(torch.float64).numpy())
    out["max_abs_diff_vs_cvxpy"] = float(np.nanmax(diff)) if Kc else 0.0
    return out


def _table(result: dict[str, Any]) -> str:
    med = result["us_per_action"]
    lines = [f"{result['task']}: {result['actions']} samples of {result['source']}; "
             f"medians of {result['repeats']} repetitions, µs per action (wall / CPU)",
             f"  cvxpy ({result['cvxpy_solver']}) per action: {med['cvxpy']['wall']:9.1f} / "
             f"{med['cvxpy']['cpu']:9.1f}"]
    for b in result["batches"]:
        m, r = med[f"layer_b{b}"], result[f"cvxpy_over_layer_b{b}"]
        call = result[f"layer_b{b}_us_per_call"]
        lines.append(f"  layer batch {b:4d}: {m['wall']:9.2f} / {m['cpu']:9.2f}  (per call "
                     f"{call['wall']:8.1f} / {call['cpu']:8.1f})  cvxpy ÷ layer ×"
                     f"{r['wall']:.0f} / ×{r['cpu']:.0f}")
    lines.append(f"  max |z − z_cvxpy| = {result['max_abs_diff_vs_cvxpy']:.2g}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) == 2 and not any(a.startswith("-") for a in argv):  # the original form
        result = bench(Path(argv[0]))
        Path(argv[1]).write_text(json.dumps(result, indent=1))
        print(json.dumps(result, indent=1))
        return 0
    p = argparse.ArgumentParser(prog="python -m acrl.bench", description=__doc__.split("\n")[0])
    p.add_argument("--task", nargs="+", default=["hc_o", "h_m"],
                   help="tasks (fresh policy) when no --run is given")
    p.add_argument("--run", type=Path, help="a trained run folder (its policy's samples)")
    p.add_argument("--actions", type=int, default=400)
    p.add_argument("--cvxpy-actions", type=int, default=None,
                   help="cvxpy on the first N samples only (default all)")
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument("--batches", type=int, nargs="+", default=list(BATCHES))
    p.add_argument("--solver", default="CLARABEL")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, help="JSON file for the results")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    results = []
    for name in ([None] if args.run is not None else args.task):
        task, y, ctx, source = samples(name, args.run, args.actions, args.seed)
        result = {"task": task.name, "source": source, "batches": args.batches,
                  **timing(task, y, ctx, args.repeats, tuple(args.batches), args.solver,
                           args.cvxpy_actions)}
        print(_table(result), flush=True)
        results.append(result)
    if args.out is not None:
        args.out.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
