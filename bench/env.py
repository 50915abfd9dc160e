"""Environment throughput of the batched DQCT simulator, with and without the lower level,
beside VMAS ``joint_passage`` stepped with random actions in the same run.

    .venv/bin/python bench/env.py                # N ∈ {1, 64, 1024, 4096}, 1 and 2 threads
    .venv/bin/python bench/env.py --sizes 1 64 1024 --threads 1
    .venv/bin/python bench/env.py --profile 1024 # where a step with the QP goes
    .venv/bin/python bench/env.py --sizes 1024 --threads 1 --locomotion go1  # with a preset

Columns (environment steps per second = N · steps / wall time):

* ``sim``: :meth:`DQCTSim.step` on random commands (the simulator saturates them; this is
  the plain-RL baseline's environment, observations and the lower level's constraint rows
  included, since the simulator builds the QP context every step);
* ``sim + QP``: random *desired* commands projected each step by ``DQCTLowerLevel`` +
  ``QPLayer("native", "detached")`` (float64), then stepped — the safe environment;
* ``VMAS``: ``vmas.make_env("joint_passage", N)`` with ``env.get_random_action`` for each
  agent (no resets, as VMAS's own benchmarks step it).

``--threads`` sets ``torch.set_num_threads``; the compiled kernels (simulator step, QP
solve) follow it and split batches of ≥ 128 environments per thread over numba threads,
and VMAS uses it for torch's intra-op parallelism.

Timings are wall-clock on whatever machine runs this; other processes on the same cores
change them, especially with 2 threads (threads then wait for each other).
"""

from __future__ import annotations

import argparse
import cProfile
import importlib
import io
import pstats
import sys
import time
from collections.abc import Callable
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bilevel import QPLayer  # noqa: E402
from blct import scenarios  # noqa: E402
from blct.config import SimParams  # noqa: E402
from blct.lower.qp import DQCTLowerLevel  # noqa: E402
from blct.model.locomotion import PRESETS, preset  # noqa: E402
from blct.sim.simulator import DQCTSim  # noqa: E402


def make_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sizes", type=int, nargs="+", default=[1, 64, 1024, 4096])
    p.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    p.add_argument("--scenario", default="left")
    p.add_argument("--pool-size", type=int, default=16)
    p.add_argument("--min-time", type=float, default=1.5, help="seconds timed per cell")
    p.add_argument("--min-steps", type=int, default=2,
                   help="steps per timed window (3 windows per cell; the fastest counts)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--no-vmas", action="store_true", help="skip the VMAS column")
    p.add_argument("--locomotion", default="ideal", choices=sorted(PRESETS),
                   help="the simulator's locomotion preset (blct.model.locomotion)")
    p.add_argument("--profile", type=int, default=None, metavar="N",
                   help="profile the step with the lower level at N envs instead")
    return p


def _time(step: Callable[[], None], min_time: float, min_steps: int, sync: Callable,
          repeats: int = 3) -> float:
    """Seconds per call of ``step``: the fastest of ``repeats`` timed windows (each at
    least ``min_time / repeats`` s and ``min_steps`` calls), after two warm-up calls. The
    minimum is the least disturbed by other processes on the same cores."""
    for _ in range(2):
        step()
    sync()
    best = float("inf")
    for _ in range(repeats):
        n, t0 = 0, time.perf_counter()
        while n < min_steps or time.perf_counter() - t0 < min_time / repeats:
            step()
            n += 1
        sync()
        best = min(best, (time.perf_counter() - t0) / n)
    return best


class DQCTBench:
    def __init__(self, pool, n: int, device: str, lower_level: bool,
                 locomotion: str = "ideal") -> None:
        self.sim = DQCTSim(pool, n, SimParams(locomotion=preset(locomotion)), seed=0,
                           device=device)
        self.n = n
        self.gen = torch.Generator(device="cpu").manual_seed(0)
        self.scale = self.sim.action_scale
        self.lower = DQCTLowerLevel(self.sim.params, device=self.sim.device) if lower_level \
            else None
        self.layer = QPLayer("native", "detached")
        _, self.context = self.sim.reset(seed=0)
        self.statuses = torch.zeros(3, dtype=torch.long)

    @torch.no_grad()
    def step(self) -> None:
        y = torch.randn(self.n, 5, generator=self.gen).to(self.sim.device) * 2 * self.scale
        if self.lower is not None:
            z, info = self.layer(self.lower(y.double(), self.context))
            self.statuses += torch.bincount(info.status.cpu(), minlength=3)
            y = z.to(self.sim.dtype)
        _, _, _, _, self.context, _ = self.sim.step(y)


class VMASBench:
    def __init__(self, n: int, device: str) -> None:
        import vmas

        self.env = vmas.make_env("joint_passage", num_envs=n, device=device,
                                 continuous_actions=True, seed=0)
        self.env.reset()

    @torch.no_grad()
    def step(self) -> None:
        actions = [self.env.get_random_action(agent) for agent in self.env.agents]
        self.env.step(actions)


def vmas_available() -> str | None:
    try:
        importlib.import_module("vmas")
    except Exception as e:  # noqa: BLE001 - report why, then skip the column
        return f"{type(e).__name__}: {e}"
    return None


def run_table(args: argparse.Namespace) -> str:
    pool = scenarios.stack(scenarios.training_pool(args.scenario, args.pool_size))
    sync = torch.cuda.synchronize if args.device.startswith("cuda") else (lambda: None)
    vmas_error = None if not args.no_vmas else "skipped (--no-vmas)"
    if vmas_error is None:
        vmas_error = vmas_available()
    rows = []
    for threads in args.threads:
        torch.set_num_threads(threads)
        for n in args.sizes:
            cells = {}
            for name, qp in (("sim", False), ("sim + QP", True)):
                bench = DQCTBench(pool, n, args.device, qp, args.locomotion)
                sec = _time(bench.step, args.min_time, args.min_steps, sync)
                cells[name] = n / sec
                if qp:
                    st = bench.statuses
                    cells["status"] = f"{int(st[0])}/{int(st[1])}/{int(st[2])}"
            if vmas_error is None:
                vb = VMASBench(n, args.device)
                cells["VMAS"] = n / _time(vb.step, args.min_time, args.min_steps, sync)
            rows.append((threads, n, cells))
            print(f"threads={threads} N={n}: " + ", ".join(
                f"{k}={v:,.0f}" if isinstance(v, float) else f"{k}={v}"
                for k, v in cells.items()), file=sys.stderr, flush=True)
    head = "| threads | N | sim (steps/s) | sim + QP (steps/s) | QP share | VMAS joint_passage " \
           "(steps/s) |\n|---:|---:|---:|---:|---:|---:|"
    lines = [head]
    for threads, n, c in rows:
        share = 1.0 - c["sim + QP"] / c["sim"]  # 1 − t_sim / t_sim+QP
        vm = f"{c['VMAS']:,.0f}" if "VMAS" in c else "—"
        lines.append(f"| {threads} | {n} | {c['sim']:,.0f} | {c['sim + QP']:,.0f} | "
                     f"{share:.0%} | {vm} |")
    device = args.device
    notes = [f"\nDevice {device}, torch {torch.__version__}, scenario {args.scenario!r}, "
             f"pool of {args.pool_size}, locomotion {args.locomotion!r}; ≥{args.min_time} s "
             "per cell, fastest of 3 windows."]
    if vmas_error is not None:
        notes.append(f"VMAS column skipped: {vmas_error}")
    notes.append("QP share: fraction of a 'sim + QP' step spent outside the bare sim step "
                 "(1 − t_sim / t_sim+QP). QP statuses (solved/relaxed/failed) over the timed "
                 "steps: " + "; ".join(f"N={n}, {t} thr: {c['status']}" for t, n, c in rows))
    return "\n".join(lines + notes)


def run_profile(args: argparse.Namespace) -> str:
    n = args.profile
    torch.set_num_threads(args.threads[0])
    pool = scenarios.stack(scenarios.training_pool(args.scenario, args.pool_size))
    bench = DQCTBench(pool, n, args.device, True, args.locomotion)
    for _ in range(3):
        bench.step()
    out = io.StringIO()
    prof = cProfile.Profile()
    steps = 10
    prof.enable()
    for _ in range(steps):
        bench.step()
    prof.disable()
    stats = pstats.Stats(prof, stream=out)
    print(f"== cProfile, N={n}, {steps} steps, {args.threads[0]} thread(s), by cumulative time",
          file=out)
    stats.sort_stats("cumulative").print_stats(25)
    print("== by own time", file=out)
    stats.sort_stats("tottime").print_stats(15)
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU]) as p:
        for _ in range(steps):
            bench.step()
    print(f"== torch.profiler, N={n}, {steps} steps: top ops by self CPU time", file=out)
    print(p.key_averages().table(sort_by="self_cpu_time_total", row_limit=20), file=out)
    return out.getvalue()


def main(argv: list[str] | None = None) -> None:
    args = make_parser().parse_args(argv)
    if args.profile is not None:
        print(run_profile(args))
        return
    print(run_table(args))


if __name__ == "__main__":
    main()
