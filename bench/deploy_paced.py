"""The onboard decision on a clock: ``--hz`` decisions per second, the process asleep between
ticks as on a robot, against the same decisions in a hot loop. One thread, batch one.

Issue 30's bar is paced 10 Hz ≤ 50 µs p50 and ≤ 100 µs p99. A hot loop keeps the code, the
map's data and the branch predictors warm; at 10 Hz the process sleeps ≈ 100 ms between
two decisions and on a shared machine other processes take the core meanwhile. Blocks
(each ``--decisions`` decisions over the states of a test-set rollout):

- ``hot``: the decisions back to back;
- ``paced``: one decision per tick, ``time.sleep`` to the next tick;
- ``paced + prewarm``: as ``paced``, with :meth:`Controller.prewarm` (one throw-away
  decision) ``--lead`` ms before each tick, the documented remedy;
- ``paced + spin``: as ``paced``, the last ``--lead`` ms before each tick spent busy-waiting
  instead of asleep (the core kept awake and ours; costs CPU, a diagnosis, not a remedy).

The blocks run in ``--rounds`` interleaved rounds (``bench/_interleave.py``'s order: hot,
paced, …, then reversed), so the load hits them alike; per block the p50/p99 of the wall time
(``perf_counter_ns``) and the thread's CPU time (``thread_time_ns``) of each decision, then
median [min–max] over the rounds, and the ratio of medians of p50 to the hot loop's.

    .venv/bin/python bench/deploy_paced.py                       # stand-in checkpoint, 10 Hz
    .venv/bin/python bench/deploy_paced.py --checkpoint <run folder> --backend onnx
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from blct.controller import Controller  # noqa: E402
from tests.controller_cases import IDEAL, make_checkpoint, training_path  # noqa: E402

sys.path.insert(0, str(ROOT / "bench"))
from _interleave import Load, order, stat  # noqa: E402

BLOCKS = ("hot", "paced", "paced + prewarm", "paced + spin")


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", type=Path, default=None,
                   help="run folder or .pt; default: a stand-in (untrained, output scaled)")
    p.add_argument("--backend", default="numpy", choices=("numpy", "onnx", "torch"))
    p.add_argument("--hz", type=float, default=10.0, help="decision rate of the paced blocks")
    p.add_argument("--decisions", type=int, default=50, help="decisions per block")
    p.add_argument("--rounds", type=int, default=4)
    p.add_argument("--lead", type=float, default=2.0,
                   help="ms before a tick of the prewarm / the start of the spin")
    p.add_argument("--blocks", nargs="+", default=list(BLOCKS), choices=BLOCKS)
    p.add_argument("--instances", type=int, default=4, help="test instances of the rollout")
    p.add_argument("--steps", type=int, default=40, help="steps of the rollout")
    p.add_argument("--split", action="store_true",
                   help="numpy backend: also time the compiled kernel (decide_batch) inside "
                        "each decision, the rest being the Python around it")
    p.add_argument("--json", type=Path, default=None, help="also write the figures here")
    return p


def _sleep_until(t: float) -> None:
    time.sleep(max(0.0, t - time.perf_counter()))


def _spin_until(t: float) -> None:
    while time.perf_counter() < t:
        pass


KERNEL_NS: list[int] = []  # with --split: wall ns of each decide_batch call


def split_kernel() -> None:
    """Time the compiled kernel inside each decision (the controller looks the name up in
    its module at every call)."""
    from blct.controller import controller as module

    inner = module.decide_batch

    def timed_kernel(*a):
        t0 = time.perf_counter_ns()
        out = inner(*a)
        KERNEL_NS.append(time.perf_counter_ns() - t0)
        return out

    module.decide_batch = timed_kernel


def run_block(kind: str, ctls: list[Controller], states: list[tuple[int, tuple]],
              hz: float, lead: float) -> tuple[np.ndarray, np.ndarray]:
    """Wall and CPU µs of each decision of one block."""
    w, c = np.empty(len(states)), np.empty(len(states))
    KERNEL_NS.clear()
    period, tick = 1.0 / hz, time.perf_counter()
    for j, (k, args) in enumerate(states):
        ctl = ctls[k]
        if kind != "hot":
            tick += period
            if kind == "paced":
                _sleep_until(tick)
            elif kind == "paced + prewarm":
                _sleep_until(tick - lead)
                ctl.prewarm()
                _sleep_until(tick)
            else:  # paced + spin
                _sleep_until(tick - lead)
                _spin_until(tick)
        t0, c0 = time.perf_counter_ns(), time.thread_time_ns()
        ctl(*args)
        c1, t1 = time.thread_time_ns(), time.perf_counter_ns()
        w[j], c[j] = (t1 - t0) / 1e3, (c1 - c0) / 1e3
    return w, c


def main(argv: list[str] | None = None) -> dict:
    args = parser().parse_args(argv)
    torch.set_num_threads(1)
    tmp = None
    ckpt = args.checkpoint
    if ckpt is None:
        tmp = tempfile.TemporaryDirectory()
        ckpt = make_checkpoint(Path(tmp.name) / "ideal.pt", IDEAL, hidden=(128, 128))
    elif ckpt.is_dir():
        ckpt = next(p for p in (ckpt / "checkpoints" / "best.pt", ckpt / "checkpoints" / "last.pt")
                    if p.is_file())
    r = training_path(ckpt, num=args.instances, steps=args.steps, noise=0.3, seed=0)
    ctls = [Controller.load(ckpt, backend=args.backend, map=lay) for lay in r["layouts"]]
    picks = np.linspace(0, len(r["state"]) - 1, args.decisions).astype(int)
    states = [(int(r["index"][i]), (r["state"][i], r["velocity"][i], r["last_cmd"][i]))
              for i in picks]
    if args.split and args.backend == "numpy":
        split_kernel()
    run_block("hot", ctls, states, args.hz, args.lead / 1e3)  # warm-up (compiled code)
    load = Load()
    res: dict[str, dict[str, list[float]]] = {
        b: {"wall_p50": [], "wall_p99": [], "cpu_p50": [], "cpu_p99": [], "kernel_p50": []}
        for b in args.blocks}
    for _, b in order(args.blocks, args.rounds):
        w, c = run_block(b, ctls, states, args.hz, args.lead / 1e3)
        if b == "paced + prewarm":  # one prewarm decision per tick: keep the timed ones
            del KERNEL_NS[::2]
        if len(KERNEL_NS) == len(w):
            res[b]["kernel_p50"].append(float(np.percentile(KERNEL_NS, 50)) / 1e3)
        for name, x in (("wall", w), ("cpu", c)):
            res[b][f"{name}_p50"].append(float(np.percentile(x, 50)))
            res[b][f"{name}_p99"].append(float(np.percentile(x, 99)))
    load.stop()
    print(f"Onboard decision ({args.backend} backend, batch one, one thread), "
          f"{args.decisions} decisions per block, {args.rounds} interleaved rounds, paced at "
          f"{args.hz:g} Hz, lead {args.lead:g} ms; µs, median [min–max] over the rounds; "
          f"checkpoint {'stand-in (untrained, output scaled)' if tmp else ckpt}. "
          f"Machine: {load}.\n")
    split = all(v["kernel_p50"] for v in res.values())
    print("| block | wall p50 | wall p99 | CPU p50 | CPU p99 | p50 × hot (wall / CPU) |"
          + (" of the wall p50: compiled kernel p50 |" if split else ""))
    print("|---|---:|---:|---:|---:|---:|" + ("---:|" if split else ""))
    hot = res.get("hot")
    for b, v in res.items():
        ratio = "—" if hot is None else " / ".join(
            f"{statistics.median(v[f'{t}_p50']) / statistics.median(hot[f'{t}_p50']):.2f}"
            for t in ("wall", "cpu"))
        print(f"| {b} | {stat(v['wall_p50']).fmt()} | {stat(v['wall_p99']).fmt()} | "
              f"{stat(v['cpu_p50']).fmt()} | {stat(v['cpu_p99']).fmt()} | {ratio} |"
              + (f" {stat(v['kernel_p50']).fmt()} |" if split else ""))
    out = {"args": {k: str(v) for k, v in vars(args).items()}, "load": load.as_dict(),
           "blocks": res}
    if args.json is not None:
        args.json.write_text(json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main()
