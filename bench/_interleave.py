"""Interleaved timing shared by ``bench/qp.py``, ``bench/env.py``, ``bench/deploy.py``,
``bench/deploy_paced.py`` and ``bench/train.py``.

On a shared machine the load drifts over seconds, so timing every repeat of A and then every
repeat of B compares A and B under different loads. Here the cells run in rounds whose
order alternates — A B, B A, A B, … (for more cells: forward, then reversed) — each call's
wall time (``perf_counter``) and CPU time of the process (``process_time``) recorded per
round, and the ratio of two cells is the ratio of their medians over the rounds they
shared. The load (``os.getloadavg``) is read before and after, with the number of cores.

Pure Python (no numpy, no torch), so ``tests/test_bench_interleave.py`` checks the order and
the statistics without timing anything.
"""

from __future__ import annotations

import os
import platform
import statistics
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

__all__ = ["Load", "Sample", "Stat", "interleave", "order", "ratio_of_medians", "stat",
           "timed"]


@dataclass(frozen=True)
class Sample:
    """One timed call: wall and CPU seconds, and the units of work it did (steps,
    instances...), so that rates and per-unit times can be taken."""

    round: int
    wall: float
    cpu: float
    units: float = 1.0


@dataclass(frozen=True)
class Stat:
    median: float
    min: float
    max: float
    n: int

    def fmt(self, spec: str = ",.1f") -> str:
        """``median [min–max]``."""
        return f"{self.median:{spec}} [{self.min:{spec}}–{self.max:{spec}}]"


def stat(values: Sequence[float]) -> Stat:
    if not values:
        raise ValueError("no values")
    return Stat(statistics.median(values), min(values), max(values), len(values))


def order(names: Sequence[str], rounds: int,
          rounds_of: Mapping[str, int] | None = None) -> list[tuple[int, str]]:
    """``(round, name)`` in run order: round ``r`` runs the cells forward when ``r`` is
    even and reversed when odd (A B, B A, A B, …). ``rounds_of[name]`` (≤ ``rounds``) keeps
    a slow cell to the first rounds only."""
    out = []
    for r in range(rounds):
        live = [n for n in names if r < (rounds_of or {}).get(n, rounds)]
        out += [(r, n) for n in (live if r % 2 == 0 else live[::-1])]
    return out


def timed(fn: Callable[[], object]) -> tuple[float, float, object]:
    """``(wall s, CPU s, fn())`` of one call."""
    c0, t0 = time.process_time(), time.perf_counter()
    out = fn()
    t1, c1 = time.perf_counter(), time.process_time()
    return t1 - t0, c1 - c0, out


def interleave(cells: Mapping[str, Callable[[], object]], rounds: int,
               rounds_of: Mapping[str, int] | None = None,
               clock: Callable[[Callable[[], object]], tuple[float, float, object]] = timed,
               ) -> dict[str, list[Sample]]:
    """Run the cells in the order of :func:`order`; per cell its samples. A cell may
    return the units of work it did (a number; default 1) — e.g. steps of a time window."""
    out: dict[str, list[Sample]] = {n: [] for n in cells}
    for r, name in order(list(cells), rounds, rounds_of):
        wall, cpu, units = clock(cells[name])
        out[name].append(Sample(r, wall, cpu,
                                float(units) if isinstance(units, int | float) else 1.0))
    return out


def per_unit(samples: Sequence[Sample], what: str = "wall") -> list[float]:
    """Seconds per unit of work of each sample (``what``: ``wall`` or ``cpu``)."""
    return [getattr(s, what) / s.units for s in samples]


def rate(samples: Sequence[Sample], what: str = "wall") -> list[float]:
    """Units of work per second of each sample."""
    return [s.units / getattr(s, what) if getattr(s, what) > 0 else float("inf")
            for s in samples]


def ratio_of_medians(a: Sequence[Sample], b: Sequence[Sample], what: str = "wall",
                     value: Callable[[Sequence[Sample], str], list[float]] = per_unit
                     ) -> float:
    """median(a) / median(b) of ``value`` (per-unit time by default), over the rounds both
    cells ran in."""
    shared = {s.round for s in a} & {s.round for s in b}
    if not shared:
        raise ValueError("the two cells share no round")
    va = value([s for s in a if s.round in shared], what)
    vb = value([s for s in b if s.round in shared], what)
    return statistics.median(va) / statistics.median(vb)


@dataclass
class Load:
    """The machine's load around a benchmark: ``Load()`` at the start, ``.stop()`` at the
    end, ``str()`` for the line a table states."""

    before: tuple[float, float, float] = field(default_factory=lambda: _loadavg())
    after: tuple[float, float, float] | None = None
    cores: int = field(default_factory=lambda: os.cpu_count() or 1)
    start: float = field(default_factory=time.time)

    def stop(self) -> Load:
        self.after = _loadavg()
        return self

    def __str__(self) -> str:
        def f(x: tuple[float, float, float]) -> str:
            return "/".join(f"{v:.2f}" for v in x)

        after = f"; after {f(self.after)}" if self.after is not None else ""
        date = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime(self.start))
        return (f"load (1/5/15 min) before {f(self.before)}{after}, on {self.cores} cores "
                f"({platform.machine()}), {date}")

    def as_dict(self) -> dict[str, object]:
        return {"before": list(self.before), "after": list(self.after or ()),
                "cores": self.cores,
                "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime(self.start))}


def _loadavg() -> tuple[float, float, float]:
    try:
        return os.getloadavg()
    except OSError:  # not on this platform
        return (float("nan"),) * 3
