"""Per-instance time of a batched QP solve + backward: the native backend against its peers.

Every method solves the same random instances (``tests.qp_cases.random_qp``: feasible,
Q ≻ 0, some rows binding at the optimum) and back-propagates a random linear loss
``Σ w·z`` to all of (Q, q, G, h); one thread, float64. The methods are timed in
interleaved rounds (``bench/_interleave.py``: native, peers…, then reversed, …), wall and
CPU time per round; each ratio is of the medians over the rounds both methods ran in, and
the table states the machine's load. Peers:

- ``native``: ``QPLayer("native", "implicit")`` (in all ``--repeats`` rounds): on CPU the
  compiled dual active-set method and the compiled KKT adjoint;
- ``native-ipm``: the same layer forced onto its interior point
  (``method="interior_point"``), for reference;
- ``cvxpylayers``: ``QPLayer("cvxpylayers")``, i.e. cvxpylayers' default diffcp path
  (diffcp's defaults: SCS for the cone program, LSQR for the derivative), with diffcp's
  thread pools set to one job. Slow, so by default it is skipped at N=4096; with ``--full`` batches
  larger than ``--subset`` are timed on their first ``--subset`` instances and the
  per-instance time extrapolated (the table says so);
- ``cvxpylayers+MOREAU``: ``QPLayer("cvxpylayers", solver="MOREAU")``;
- ``moreau``: ``moreau.torch.Solver`` called directly on the dense QP (P = Q,
  A = G, nonnegative cone), when the ``moreau`` package (the ``bench`` extra) imports.

    .venv/bin/python bench/qp.py                # DQCT size: n=5, m=24
    .venv/bin/python bench/qp.py --small        # n=4, m=12
    .venv/bin/python bench/qp.py --full         # also cvxpylayers (diffcp) at N=4096
"""

from __future__ import annotations

import os

# One thread everywhere, set before the solvers' thread pools start (Moreau uses rayon).
for _var in ("RAYON_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import importlib.util  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402
from collections.abc import Callable  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from pathlib import Path  # noqa: E402

import torch  # noqa: E402
from torch import Tensor  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bilevel import FAILED, QP, QPLayer  # noqa: E402
from tests.qp_cases import random_qp  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _interleave import Load, Stat, interleave, per_unit, ratio_of_medians, stat  # noqa: E402

PEERS = ("native", "native-ipm", "cvxpylayers", "cvxpylayers+MOREAU", "moreau")
# diffcp runs a thread pool per batch unless told otherwise; one job = one thread.
DIFFCP_ONE_THREAD = {"n_jobs_forward": 1, "n_jobs_backward": 1}


@dataclass
class Row:
    N: int
    method: str
    us_per_instance: float | None  # median wall µs per instance over the rounds
    max_dz: float | None = None  # max |z − z_native| over the instances timed
    failed: int = 0
    note: str = ""
    wall: Stat | None = None  # µs per instance, over the rounds
    cpu: Stat | None = None
    ratio_wall: float | None = None  # ratio of medians method / native, shared rounds
    ratio_cpu: float | None = None


def make_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sizes", type=int, nargs="+", default=[1, 64, 1024, 4096],
                   help="batch sizes N")
    p.add_argument("--small", action="store_true", help="n=4, m=12 instead of n=5, m=24")
    p.add_argument("--full", action="store_true",
                   help="also time cvxpylayers (diffcp) at N=4096 (on a subset)")
    p.add_argument("--subset", type=int, default=1024,
                   help="with --full: largest batch timed in full for cvxpylayers (diffcp)")
    p.add_argument("--repeats", "--rounds", dest="repeats", type=int, default=5,
                   help="interleaved rounds (each times every method once, the order "
                        "alternating A B …, … B A); native runs in all of them")
    p.add_argument("--peer-repeats", type=int, default=3,
                   help="rounds a peer other than native runs in (the first ones, ≤ "
                        "--repeats); its ratio to native is taken over those rounds")
    p.add_argument("--min-round-time", type=float, default=0.2,
                   help="seconds a method runs per round (repeated calls; one at least)")
    p.add_argument("--peers", nargs="+", default=list(PEERS), choices=PEERS,
                   help="methods to time")
    p.add_argument("--active-fraction", type=float, default=0.1,
                   help="share of rows tight at the generator's feasible point")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1,
                   help="torch threads (the native kernels follow it at N ≥ 256)")
    return p


# ---------------------------------------------------------------------------- methods
def _leaves(qp: QP) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    return tuple(x.detach().clone().requires_grad_(True) for x in (qp.Q, qp.q, qp.G, qp.h))


def layer_step(layer: QPLayer) -> Callable[[QP, Tensor], tuple[Tensor, int]]:
    """solve + backward through a QPLayer; returns (z, number of failed instances)."""

    def step(qp: QP, w: Tensor) -> tuple[Tensor, int]:
        Q, q, G, h = _leaves(qp)
        z, info = layer(QP(Q, q, G, h))
        (w * z).sum().backward()
        return z.detach(), int((info.status == FAILED).sum())

    return step


def moreau_step(n: int, m: int) -> Callable[[QP, Tensor], tuple[Tensor, int]]:
    """solve + backward with ``moreau.torch.Solver`` on the dense QP (one solver per N)."""
    import moreau
    from moreau.torch import Solver

    solvers: dict[int, Solver] = {}
    P_ro, P_ci = torch.arange(0, n * n + 1, n), torch.arange(n).repeat(n)
    A_ro, A_ci = torch.arange(0, m * n + 1, n), torch.arange(n).repeat(m)

    def step(qp: QP, w: Tensor) -> tuple[Tensor, int]:
        B = qp.batch_size
        if B not in solvers:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                solvers[B] = Solver(n, m, P_ro, P_ci, A_ro, A_ci,
                                    moreau.Cones(num_nonneg_cones=m),
                                    settings=moreau.Settings(device="cpu", batch_size=B))
        Q, q, G, h = _leaves(qp)
        sol = solvers[B].solve(Q.reshape(B, n * n), G.reshape(B, m * n), q, h)
        x = sol.x.reshape(B, n)
        (w * x).sum().backward()
        status = solvers[B].info.status
        failed = sum(1 for s in status if getattr(s, "name", str(s)) != "Solved")
        return x.detach(), failed

    return step


def _cell(step, qp: QP, w: Tensor, k: int, min_time: float) -> Callable[[], int]:
    """One round of a method: ``step`` called until ``min_time`` s have passed (at least
    once); returns the instances solved (the units of the round)."""

    def cell() -> int:
        t0, calls = time.perf_counter(), 0
        while calls == 0 or time.perf_counter() - t0 < min_time:
            step(qp, w)
            calls += 1
        return calls * k

    return cell


def subset(qp: QP, k: int) -> QP:
    qp = qp.expanded()
    return QP(qp.Q[:k], qp.q[:k], qp.G[:k], qp.h[:k])


# ------------------------------------------------------------------------------ main
def run(args: argparse.Namespace) -> list[Row]:
    torch.set_num_threads(args.threads)
    n, m = (4, 12) if args.small else (5, 24)
    peers = list(args.peers)
    skipped: dict[str, str] = {}
    if "moreau" in peers or "cvxpylayers+MOREAU" in peers:
        if importlib.util.find_spec("moreau") is None:
            why = "the `moreau` package is not installed (pip install moreau, `bench` extra)"
            for name in ("moreau", "cvxpylayers+MOREAU"):
                if name in peers:
                    peers.remove(name)
                    skipped[name] = why
    steps = {
        "native": layer_step(QPLayer("native", "implicit")),
        "native-ipm": layer_step(QPLayer("native", "implicit", method="interior_point")),
        "cvxpylayers": layer_step(QPLayer("cvxpylayers", solver_args=DIFFCP_ONE_THREAD)),
    }
    if "cvxpylayers+MOREAU" in peers:
        steps["cvxpylayers+MOREAU"] = layer_step(QPLayer("cvxpylayers", solver="MOREAU"))
    if "moreau" in peers:
        steps["moreau"] = moreau_step(n, m)

    rows: list[Row] = []
    for name, why in skipped.items():
        rows.append(Row(0, name, None, note=f"skipped: {why}"))
    for N in args.sizes:
        qp = random_qp(N, n, m, seed=args.seed, active_fraction=args.active_fraction)
        w = torch.randn(N, n, generator=torch.Generator().manual_seed(args.seed + 1),
                        dtype=torch.float64)
        cells: dict[str, Callable[[], int]] = {}
        done: dict[str, tuple[Tensor, int, int, str]] = {}  # z, failed, k, note
        for name in ["native", *[p for p in peers if p != "native"]]:
            k, note = N, ""
            if name == "cvxpylayers" and N > args.subset:
                if not args.full:
                    rows.append(Row(N, name, None, note="skipped (use --full)"))
                    continue
                k = args.subset
                note = f"timed on {k} of {N} instances, per-instance time extrapolated"
            part, wk = subset(qp, k), w[:k]
            try:  # warm-up: compiles / caches the layer for this shape
                z, failed = steps[name](part, wk)
            except Exception as err:  # noqa: BLE001 - report and go on with the others
                rows.append(Row(N, name, None, note=f"error: {type(err).__name__}: {err}"))
                continue
            done[name] = (z, failed, k, note)
            cells[name] = _cell(steps[name], part, wk, k, args.min_round_time)
        rounds_of = {nm: min(args.peer_repeats, args.repeats) for nm in cells if nm != "native"}
        samples = interleave(cells, args.repeats, rounds_of)
        z_nat = done["native"][0]
        for name, smp in samples.items():
            z, failed, k, note = done[name]
            wall = stat([1e6 * x for x in per_unit(smp, "wall")])
            cpu = stat([1e6 * x for x in per_unit(smp, "cpu")])
            note = "; ".join(x for x in (f"{len(smp)} rounds", note) if x)
            dz = 0.0 if name == "native" else float((z - z_nat[:k]).abs().max())
            rows.append(Row(N, name, wall.median, dz, failed, note, wall, cpu,
                            ratio_of_medians(smp, samples["native"], "wall"),
                            ratio_of_medians(smp, samples["native"], "cpu")))
    return rows


def table(rows: list[Row], args: argparse.Namespace, load: Load | None = None) -> str:
    n, m = (4, 12) if args.small else (5, 24)
    lines = [
        f"QP solve + backward, n={n}, m={m}, float64, torch {torch.__version__}, "
        f"{torch.get_num_threads()} thread(s), {platform.machine()} "
        f"({os.cpu_count()} cores visible), active_fraction={args.active_fraction}",
        "",
        "Interleaved rounds (each round times every method once, the order alternating); "
        "µs per instance, median [min–max] over the rounds; × native = ratio of the medians "
        "over the rounds both ran in (wall, and CPU time of the process)."
        + (f" Machine: {load}." if load is not None else ""),
        "",
        "| N | method | wall µs / instance | CPU µs / instance | × native (wall) | "
        "× native (CPU) | max abs Δz vs native | failed | note |",
        "|---:|---|---:|---:|---:|---:|---:|---:|---|",
    ]
    for r in rows:
        if r.wall is None or r.cpu is None:
            lines.append(f"| {r.N or '—'} | {r.method} | — | — | — | — | — | — | {r.note} |")
            continue
        dz = "—" if r.method == "native" else f"{r.max_dz:.1e}"
        lines.append(f"| {r.N} | {r.method} | {r.wall.fmt()} | {r.cpu.fmt()} | "
                     f"{r.ratio_wall:.2f} | {r.ratio_cpu:.2f} | {dz} | {r.failed} | {r.note} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    args = make_parser().parse_args(argv)
    warnings.filterwarnings("ignore", category=DeprecationWarning)
    warnings.filterwarnings("ignore", category=UserWarning)
    load = Load()
    rows = run(args)
    print(table(rows, args, load.stop()))


if __name__ == "__main__":
    main()
