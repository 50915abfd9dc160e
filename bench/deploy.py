"""Per-decision latency of one team's decision at batch one: the training-time path against
the onboard controller (blct.controller) on its three actor backends. One thread.

A decision is measured state → command: observation and lower-level rows, normalised
observation, the actor's mean, the QP solve, the command. Paths:

- ``training-time (torch)``: ``DQCTSim.observe_at`` + ``PPO.predict`` (policy mean +
  ``QPLayer``), batch one: what evaluation runs today;
- ``controller numpy``: ``Controller(backend="numpy")``, one compiled call (the lean path);
- ``controller onnx``: ``Controller(backend="onnx")``: compiled observation/rows, ONNX
  Runtime actor (one intra-op thread), compiled solve (skipped without the deploy extra);
- ``controller torch``: ``Controller(backend="torch")``: the same with the actor in torch.

The states are those of a test-set rollout of the training-time path (first
``--instances`` instances of the scenario, ``--steps`` steps, commands + 0.3·N(0, 1) so the
states spread towards the walls); every path decides at every state, the paths
interleaved per repeat so that load on the machine hits all of them alike. Each path also
runs *with cold caches* (8 MiB written between two decisions, untimed: onboard at 10 Hz
other work runs between decisions, and a hot loop measures a warm L1/L2), and *paced*:
``--paced-decisions`` decisions on a ``--paced`` Hz clock (10 Hz, the paper's rate), the
process asleep in between, as onboard (one run, in two blocks per path, the paths
interleaved A B …, … B A; on a shared machine the other processes take the core
meanwhile; ``bench/deploy_paced.py`` has the paced decision against a hot loop). Wall time
(``perf_counter_ns``) and CPU time of the thread (``thread_time_ns``) per decision;
percentiles per repeat, then the median over ``--repeats`` repeats.

    .venv/bin/python bench/deploy.py                              # stand-in checkpoints
    .venv/bin/python bench/deploy.py --checkpoint runs/left/qp-detached/<time> [...]

Without ``--checkpoint`` two stand-in checkpoints are made (the default architecture, an
untrained actor whose output is scaled so commands reach the limits and the walls; the
ideal world, and go1 with the robust lower level). Writes ``results/deploy/bench.md``
and ``bench.json`` (``--name`` another stem).
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from blct import scenarios  # noqa: E402
from blct.checkpoint import load_checkpoint  # noqa: E402
from blct.config import sim_params  # noqa: E402
from blct.controller import CERTIFIED, Controller  # noqa: E402
from blct.experiments.build import evaluation_ppo  # noqa: E402
from blct.run_config import RunConfig  # noqa: E402
from blct.sim.simulator import DQCTSim  # noqa: E402
from tests.controller_cases import GO1_ROBUST, IDEAL, make_checkpoint, training_path  # noqa: E402

sys.path.insert(0, str(ROOT / "bench"))
from _interleave import Load, order  # noqa: E402

PATHS = ("training-time (torch)", "controller numpy", "controller onnx", "controller torch")
COLD_BYTES = 8 << 20  # written between two decisions of a "cold caches" row: 8 MiB


def world_label(cfg: RunConfig | dict) -> str:
    p = cfg.sim if isinstance(cfg, RunConfig) else sim_params(cfg)
    name = cfg.scenario.name if isinstance(cfg, RunConfig) else cfg["scenario"]["name"]
    world = "go1" if p.locomotion.active else "ideal"
    robust = p.lower.predict_lag or p.lower.tube > 0
    return f"{name}, {world}" + (", robust lower level" if robust else "")


def deciders(ckpt: Path, layout, params, ppo):
    """Per path a ``(set_map(layout), decide(state, velocity, last_cmd))`` pair."""
    out = {}
    sim = DQCTSim(scenarios.stack([layout]), 1, params, fixed_assignment=True)
    sim.reset(seed=0)
    zero = torch.zeros(1, dtype=torch.long)

    def training(st, vel, last):
        obs, ctx = sim.observe_at(torch.from_numpy(st).float()[None],
                                  torch.from_numpy(last).float()[None], zero,
                                  torch.from_numpy(vel).float()[None])
        return ppo.predict(obs, ctx)[0].numpy()

    out[PATHS[0]] = training
    for backend, name in zip(("numpy", "onnx", "torch"), PATHS[1:], strict=True):
        try:
            ctl = Controller.load(ckpt, backend=backend, map=layout)
        except ImportError:
            continue
        out[name] = (lambda c: (lambda st, vel, last: c(st, vel, last_cmd=last)))(ctl)
        out[name].controller = ctl
    return out


def bench_checkpoint(ckpt: Path, instances: int, steps: int, repeats: int,
                     cold: bool = True, paced_hz: float = 10.0, paced_n: int = 100) -> dict:
    ckpt = ckpt if ckpt.suffix == ".pt" else _best(ckpt)
    blob = load_checkpoint(ckpt)
    cfg = RunConfig.from_dict({**blob["config"], "device": "cpu"})
    ppo, params = evaluation_ppo(cfg, blob), cfg.sim
    r = training_path(ckpt, num=instances, steps=steps, noise=0.3, seed=0)
    layouts = r["layouts"]
    by_map = [np.nonzero(r["index"] == k)[0] for k in range(len(layouts))]
    per_map = [deciders(ckpt, lay, params, ppo) for lay in layouts]
    names = [n for n in PATHS if n in per_map[0]]
    # warm-up (compiles, caches), and the agreement of every path with the training one
    agree, stopped = {n: 0.0 for n in names}, 0
    for k, rows in enumerate(by_map):
        for i in rows:
            args = (r["state"][i], r["velocity"][i], r["last_cmd"][i])
            ref = per_map[k][PATHS[0]](*args)
            for n in names:
                z = per_map[k][n](*args)
                ctl = getattr(per_map[k][n], "controller", None)
                if ctl is not None and ctl.status[0] != CERTIFIED:
                    stopped += n == PATHS[1]
                    continue
                agree[n] = max(agree[n], float(np.abs(z - ref).max()))
    variants = [(n, False) for n in names] + ([(n, True) for n in names] if cold else [])
    label = {v: v[0] + (" (cold caches)" if v[1] else "") for v in variants}
    wall = {label[v]: [] for v in variants}
    cpu = {label[v]: [] for v in variants}
    scratch = np.ones(COLD_BYTES // 8)
    for _, v in order(variants, repeats):  # A B …, … B A: load hits every path alike
        n, evict = v
        w, c = [], []
        for k, rows in enumerate(by_map):
            decide = per_map[k][n]
            for i in rows:
                args = (r["state"][i], r["velocity"][i], r["last_cmd"][i])
                if evict:  # other work between two decisions: caches hold none of ours
                    scratch += 1.0
                t0, c0 = time.perf_counter_ns(), time.thread_time_ns()
                decide(*args)
                c1, t1 = time.thread_time_ns(), time.perf_counter_ns()
                w.append(t1 - t0)
                c.append(c1 - c0)
        wall[label[v]].append(np.array(w) / 1e3)
        cpu[label[v]].append(np.array(c) / 1e3)

    if paced_hz > 0:  # decisions on a clock, the process asleep in between (onboard)
        picks = np.linspace(0, len(r["state"]) - 1, paced_n).astype(int)
        halves = (picks[0::2], picks[1::2])  # two blocks per path: A B …, … B A
        period = 1.0 / paced_hz
        pw = {n: [] for n in names}
        pc = {n: [] for n in names}
        for half, n in order(names, 2):
            tick = time.perf_counter()
            for i in halves[half]:
                k = int(r["index"][i])
                args = (r["state"][i], r["velocity"][i], r["last_cmd"][i])
                tick += period
                time.sleep(max(0.0, tick - time.perf_counter()))
                t0, c0 = time.perf_counter_ns(), time.thread_time_ns()
                per_map[k][n](*args)
                c1, t1 = time.thread_time_ns(), time.perf_counter_ns()
                pw[n].append(t1 - t0)
                pc[n].append(c1 - c0)
        for n in names:
            key = f"{n} (paced {paced_hz:g} Hz)"
            wall[key], cpu[key] = [np.array(pw[n]) / 1e3], [np.array(pc[n]) / 1e3]

    def stats(runs):
        per = [{"p50": float(np.percentile(x, 50)), "p99": float(np.percentile(x, 99)),
                "max": float(x.max()), "mean": float(x.mean())} for x in runs]
        return {k: statistics.median(p[k] for p in per) for k in per[0]} | {
            "p50_runs": [round(p["p50"], 2) for p in per]}

    def p50(x):
        return float(np.percentile(x, 50))

    ratio = {}  # per row: ratio of the medians of the repeats' p50 to the training path's
    for suffix in ("", " (cold caches)", f" (paced {paced_hz:g} Hz)"):
        ref = PATHS[0] + suffix
        for n in names:
            if ref in wall and n + suffix in wall and len(wall[ref]) == len(wall[n + suffix]):
                ratio[n + suffix] = {
                    t: statistics.median(map(p50, runs[n + suffix]))
                    / statistics.median(map(p50, runs[ref]))
                    for t, runs in (("wall", wall), ("cpu", cpu))}

    return {"checkpoint": str(ckpt), "world": world_label(cfg), "decisions": int(len(r["state"])),
            "hidden": list(cfg.train.hidden), "stopped": int(stopped),
            "max_abs_diff_vs_training": agree,
            "paths": {n: {"wall_us": stats(wall[n]), "cpu_us": stats(cpu[n]),
                          "p50_vs_training": ratio.get(n, {})} for n in wall}}


def _best(folder: Path) -> Path:
    for name in ("best.pt", "last.pt"):
        if (folder / "checkpoints" / name).is_file():
            return folder / "checkpoints" / name
    raise SystemExit(f"{folder}: no checkpoints/best.pt or last.pt")


def markdown(results: list[dict], meta: dict) -> str:
    lines = ["# One decision for one team at batch one (µs)", "",
             f"{meta['cpu']}, Python {meta['python']}, torch {meta['torch']}, one thread; "
             f"{meta['repeats']} repeats, the paths interleaved (A B …, … B A), median over "
             "repeats of each percentile. Wall time and the thread's CPU time per decision; "
             "× training = ratio of the medians of the repeats' p50 to the training-time "
             "path's (same repeats; the paced rows: one run each, in two blocks per path "
             "interleaved A B …, … B A; see also bench/deploy_paced.py). "
             f"Machine: {meta.get('load', '?')}. Regenerate: `" + meta["command"] + "`.", ""]
    for res in results:
        lines += [f"## {res['world']} — actor {res['hidden']}, {res['decisions']} states "
                  f"(test-set rollout)", "",
                  f"checkpoint `{res['checkpoint']}`; lean path stopped (not certified) at "
                  f"{res['stopped']} of {res['decisions']} states.", "",
                  "| path | wall p50 | wall p99 | wall max | CPU p50 | CPU p99 | CPU max | "
                  "× training p50 (wall / CPU) | max \\|Δ command\\| vs training path |",
                  "|---|---|---|---|---|---|---|---|---|"]
        for n, p in res["paths"].items():
            w, c = p["wall_us"], p["cpu_us"]
            base = n[:n.rindex(" (")] if n.endswith((" (cold caches)", " Hz)")) else n
            diff = res["max_abs_diff_vs_training"][base]
            rt = p.get("p50_vs_training", {})
            ratio = "—" if rt.get("wall") is None else f"{rt['wall']:.2f} / {rt['cpu']:.2f}"
            lines.append(f"| {n} | {w['p50']:.1f} | {w['p99']:.1f} | {w['max']:.0f} | "
                         f"{c['p50']:.1f} | {c['p99']:.1f} | {c['max']:.0f} | {ratio} | "
                         f"{diff:.1e} |")
        lines.append("")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--checkpoint", action="append", type=Path,
                    help="run folder or .pt (repeatable); default: two stand-in checkpoints")
    ap.add_argument("--instances", type=int, default=10)
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--paced", type=float, default=10.0,
                    help="rate (Hz) of the paced rows, the process asleep between decisions "
                         "(0: none)")
    ap.add_argument("--paced-decisions", type=int, default=100)
    ap.add_argument("--no-cold", action="store_true",
                    help="skip the cold-cache rows (8 MiB written between two decisions)")
    ap.add_argument("--out", type=Path, default=ROOT / "results" / "deploy")
    ap.add_argument("--name", default="bench", help="file stem of the .md / .json written")
    args = ap.parse_args()
    torch.set_num_threads(1)
    ckpts = args.checkpoint
    tmp = None
    if not ckpts:
        tmp = tempfile.TemporaryDirectory()
        ckpts = [make_checkpoint(Path(tmp.name) / "ideal.pt", IDEAL, hidden=(128, 128)),
                 make_checkpoint(Path(tmp.name) / "go1r.pt", GO1_ROBUST, seed=1,
                                 hidden=(128, 128))]
    results = []
    load = Load()
    for c in ckpts:
        res = bench_checkpoint(c, args.instances, args.steps, args.repeats, not args.no_cold,
                               args.paced, args.paced_decisions)
        if tmp is not None:
            res["checkpoint"] = f"stand-in ({c.name}: untrained, output scaled)"
        results.append(res)
        for n, p in res["paths"].items():
            print(f"{res['world']:32s} {n:36s} wall p50 {p['wall_us']['p50']:7.1f} "
                  f"p99 {p['wall_us']['p99']:7.1f} max {p['wall_us']['max']:8.0f} | cpu p50 "
                  f"{p['cpu_us']['p50']:7.1f} p99 {p['cpu_us']['p99']:7.1f} µs")
    meta = {"cpu": _cpu(), "python": platform.python_version(), "torch": torch.__version__,
            "repeats": args.repeats, "cold_bytes": COLD_BYTES, "load": str(load.stop()),
            "load_avg": load.as_dict(),
            "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
            "command": "python bench/deploy.py " + " ".join(sys.argv[1:])}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / f"{args.name}.md").write_text(markdown(results, meta))
    (args.out / f"{args.name}.json").write_text(json.dumps({"meta": meta, "results": results},
                                                           indent=1))
    print(f"wrote {args.out / (args.name + '.md')}")


def _cpu() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip() + f" ({os.cpu_count()} cores)"
    except OSError:
        pass
    return platform.processor() or platform.machine()


if __name__ == "__main__":
    main()
