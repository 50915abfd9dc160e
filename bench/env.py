"""Environment throughput of the batched DQCT simulator, with and without the lower level,
beside VMAS ``joint_passage`` stepped with random actions in the same run.

    .venv/bin/python bench/env.py                # N ∈ {1, 64, 1024, 4096}, 1 and 2 threads
    .venv/bin/python bench/env.py --sizes 1 64 1024 --threads 1
    .venv/bin/python bench/env.py --profile 1024 # where a step with the QP goes
    .venv/bin/python bench/env.py --sizes 1024 --threads 1 --locomotion go1  # one world only

Every cell of one (threads, N) — the bare and the safe simulator in each world of
``--locomotion`` (default the ideal and the ``go1`` world, the locomotion model on), and
VMAS — runs in ``--rounds`` interleaved rounds (``bench/_interleave.py``: every cell once
per round, the order alternating), a window of ``--min-time / --rounds`` s each; steps/s
median [min–max] over the rounds in wall and in CPU time, and the ratios (each world to
the first, each to VMAS) are ratios of medians over the same rounds; the table states the
machine's load.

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

Other processes on the same cores change wall times, especially with 2 threads (threads
then wait for each other); CPU time is the steadier figure on a loaded machine.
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

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _interleave import Load, interleave, rate, ratio_of_medians, stat  # noqa: E402


def make_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sizes", type=int, nargs="+", default=[1, 64, 1024, 4096])
    p.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    p.add_argument("--scenario", default="left")
    p.add_argument("--pool-size", type=int, default=16)
    p.add_argument("--min-time", type=float, default=1.5,
                   help="seconds timed per cell, split over the rounds")
    p.add_argument("--rounds", type=int, default=5,
                   help="interleaved rounds: each times every cell once, the order "
                        "alternating (A B …, … B A)")
    p.add_argument("--min-steps", type=int, default=2, help="steps per cell per round, at least")
    p.add_argument("--device", default="cpu")
    p.add_argument("--no-vmas", action="store_true", help="skip the VMAS column")
    p.add_argument("--locomotion", nargs="+", default=["ideal", "go1"], choices=sorted(PRESETS),
                   help="the simulator's locomotion presets (blct.model.locomotion), each a "
                        "world of the table; ratios are to the first")
    p.add_argument("--profile", type=int, default=None, metavar="N",
                   help="profile the step with the lower level at N envs instead")
    return p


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


def _window(step: Callable[[], None], n: int, seconds: float, min_steps: int,
            sync: Callable) -> Callable[[], int]:
    """One round of a cell: ``step`` for ``seconds`` (and ``min_steps`` calls at least);
    returns the environment steps done (N · calls)."""

    def cell() -> int:
        calls, t0 = 0, time.perf_counter()
        while calls < min_steps or time.perf_counter() - t0 < seconds:
            step()
            calls += 1
        sync()
        return n * calls

    return cell


def run_table(args: argparse.Namespace) -> str:
    load = Load()
    pool = scenarios.stack(scenarios.training_pool(args.scenario, args.pool_size))
    sync = torch.cuda.synchronize if args.device.startswith("cuda") else (lambda: None)
    vmas_error = None if not args.no_vmas else "skipped (--no-vmas)"
    if vmas_error is None:
        vmas_error = vmas_available()
    worlds = list(dict.fromkeys(args.locomotion))
    base = worlds[0]
    window = args.min_time / args.rounds
    rows = []
    for threads in args.threads:
        torch.set_num_threads(threads)
        for n in args.sizes:
            benches: dict[str, DQCTBench | VMASBench] = {}
            for world in worlds:
                benches[f"sim {world}"] = DQCTBench(pool, n, args.device, False, world)
                benches[f"sim + QP {world}"] = DQCTBench(pool, n, args.device, True, world)
            if vmas_error is None:
                benches["VMAS"] = VMASBench(n, args.device)
            for b in benches.values():  # warm-up: compiles, caches
                for _ in range(2):
                    b.step()
            sync()
            cells = {k: _window(b.step, n, window, args.min_steps, sync)
                     for k, b in benches.items()}
            samples = interleave(cells, args.rounds)
            statuses = {w: benches[f"sim + QP {w}"].statuses for w in worlds}
            rows.append((threads, n, samples, statuses))
            print(f"threads={threads} N={n}: " + ", ".join(
                f"{k}={stat(rate(v)).median:,.0f}" for k, v in samples.items()),
                file=sys.stderr, flush=True)
    load.stop()
    head = ("| threads | N | world | sim (steps/s) | sim + QP (steps/s) | sim + QP, CPU "
            "(steps/CPU-s) | QP share | sim + QP × " + base + " (wall / CPU) | sim + QP × "
            "VMAS (wall / CPU) |\n|---:|---:|---|---:|---:|---:|---:|---:|---:|")
    lines = [head]
    for threads, n, smp, _ in rows:
        for world in worlds:
            sim, qp = smp[f"sim {world}"], smp[f"sim + QP {world}"]
            share = 1.0 - stat(rate(qp)).median / stat(rate(sim)).median
            ref = smp[f"sim + QP {base}"]
            vs_base = "—" if world == base else (
                f"**{ratio_of_medians(qp, ref, 'wall', rate):.2f}** / "
                f"{ratio_of_medians(qp, ref, 'cpu', rate):.2f}")
            vs_vmas = "—" if "VMAS" not in smp else (
                f"{ratio_of_medians(qp, smp['VMAS'], 'wall', rate):.1f}× / "
                f"{ratio_of_medians(qp, smp['VMAS'], 'cpu', rate):.1f}×")
            lines.append(f"| {threads} | {n} | {world} | {stat(rate(sim)).fmt(',.0f')} | "
                         f"{stat(rate(qp)).fmt(',.0f')} | {stat(rate(qp, 'cpu')).fmt(',.0f')} "
                         f"| {share:.0%} | {vs_base} | {vs_vmas} |")
        if "VMAS" in smp:
            lines.append(f"| {threads} | {n} | VMAS joint_passage | "
                         f"{stat(rate(smp['VMAS'])).fmt(',.0f')} | — | "
                         f"{stat(rate(smp['VMAS'], 'cpu')).fmt(',.0f')} | — | — | — |")
    notes = [f"\nDevice {args.device}, torch {torch.__version__}, scenario {args.scenario!r}, "
             f"pool of {args.pool_size}; {args.rounds} interleaved rounds (every cell once per "
             f"round, the order alternating), {window:.2f} s per cell per round; steps/s median "
             "[min–max] over the rounds; ratios of medians over the same rounds. CPU = the "
             f"process's CPU time (all threads). Machine: {load}."]
    if vmas_error is not None:
        notes.append(f"VMAS column skipped: {vmas_error}")
    notes.append("QP share: fraction of a 'sim + QP' step spent outside the bare sim step "
                 "(1 − t_sim / t_sim+QP). QP statuses (solved/relaxed/failed) over all steps: "
                 + "; ".join(f"N={n}, {t} thr, {w}: {int(st[0])}/{int(st[1])}/{int(st[2])}"
                             for t, n, _, sts in rows for w, st in sts.items()))
    return "\n".join(lines + notes)


def run_profile(args: argparse.Namespace) -> str:
    n = args.profile
    torch.set_num_threads(args.threads[0])
    pool = scenarios.stack(scenarios.training_pool(args.scenario, args.pool_size))
    bench = DQCTBench(pool, n, args.device, True, args.locomotion[0])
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
