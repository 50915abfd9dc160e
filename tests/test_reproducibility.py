"""Same seed and thread count → the same record, byte for byte, whether or not the run was
killed and resumed on the way.

Smoke runs of ``examples/dqct.py`` (a few PPO iterations, 10 s episodes): a reference, one
SIGKILLed after its first checkpoints and resumed with nothing but ``resume=<folder>`` (the
same bytes as the reference), one of another seed (other bytes). The slow tier (``-m slow``)
adds a second uninterrupted run and kills at random moments, 20 times.
"""

from __future__ import annotations

import csv
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
SMOKE = ["+scenario=left", "train=smoke", "scenario.pool_size=4", "eval.instances=6",
         "threads=1", "eval.gif=false", "train.checkpoint_every=1", "sim.time_limit=10",
         "eval.noise_seeds=1"]
RECORD = ("metrics.csv", "eval.json")


def command(*args: str) -> list[str]:
    return [sys.executable, str(ROOT / "examples" / "dqct.py"), *args]


def run(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run(command(*args), cwd=cwd, capture_output=True, text=True, timeout=600)


def rows(path: Path) -> list[dict[str, str]]:
    return list(csv.DictReader(path.open()))


def kill_when(out: Path, cwd: Path, ready) -> None:
    """Start a run into ``out`` and SIGKILL it as soon as ``ready()`` holds."""
    proc = subprocess.Popen(command(*SMOKE, f"hydra.run.dir={out}"), cwd=cwd,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 300
    try:
        while proc.poll() is None and not ready() and time.monotonic() < deadline:
            time.sleep(0.02)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()


def resume(out: Path, cwd: Path) -> None:
    res = run(f"resume={out}", f"hydra.run.dir={cwd / 'unused'}", cwd=cwd)
    assert res.returncode == 0, res.stderr[-3000:]
    assert not (cwd / "unused").exists()  # the resumed folder is the only one written


def assert_same_record(a: Path, b: Path) -> None:
    for name in RECORD:
        assert (a / name).read_bytes() == (b / name).read_bytes(), name
    iterations = [float(r["iteration"]) for r in rows(b / "metrics.csv")]
    assert iterations == sorted(set(iterations)), "one row per iteration"
    timing = [float(r["iteration"]) for r in rows(b / "timing.csv")]
    assert timing == iterations
    wall = [float(r["wall_time_s"]) for r in rows(b / "timing.csv")]
    assert wall == sorted(wall), "the wall clock continues across the resume"


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("reference")
    res = run(*SMOKE, f"hydra.run.dir={tmp / 'run'}", cwd=tmp)
    assert res.returncode == 0, res.stderr[-3000:]
    return tmp / "run"


def test_the_record_holds_learning_and_outcomes_not_timing(reference: Path):
    assert len(rows(reference / "metrics.csv")) == 4  # 1024 steps / 256 per iteration
    # timing lives beside the record, not in it
    assert "fps" not in rows(reference / "metrics.csv")[0]
    assert "planning_time_per_decision_s" not in (reference / "eval.json").read_text()
    assert "planning_time_per_decision_s" in (reference / "timing.json").read_text()


@pytest.mark.slow  # the killed-and-resumed run below checks the same bytes in the default tier
def test_same_seed_same_bytes(reference: Path, tmp_path: Path):
    res = run(*SMOKE, f"hydra.run.dir={tmp_path / 'run'}", cwd=tmp_path)
    assert res.returncode == 0, res.stderr[-3000:]
    for name in RECORD:
        assert (reference / name).read_bytes() == (tmp_path / "run" / name).read_bytes(), name


def test_other_seed_other_record(reference: Path, tmp_path: Path):
    res = run(*SMOKE, "seed=1", "eval.enabled=false", f"hydra.run.dir={tmp_path / 'run'}",
              cwd=tmp_path)
    assert res.returncode == 0, res.stderr[-3000:]
    other = (tmp_path / "run" / "metrics.csv").read_bytes()
    assert (reference / "metrics.csv").read_bytes() != other


def test_killed_and_resumed_run_ends_with_the_same_record(reference: Path, tmp_path: Path):
    out = tmp_path / "run"

    def two_checkpoints_written() -> bool:  # killed mid-run, after iteration 2's checkpoint
        m = out / "metrics.csv"
        return m.exists() and len(m.read_text().splitlines()) >= 3

    kill_when(out, tmp_path, two_checkpoints_written)
    assert not (out / "eval.json").exists(), "the run finished before it was killed"
    resume(out, tmp_path)
    assert_same_record(reference, out)


@pytest.mark.slow
def test_killed_at_random_moments_twenty_times(reference: Path, tmp_path: Path):
    rng = random.Random(0)
    for trial in range(20):
        out = tmp_path / f"run{trial}"
        delay = rng.uniform(0.0, 15.0)  # start-up, training, validation or evaluation
        start = time.monotonic()
        kill_when(out, tmp_path, lambda s=start, d=delay: time.monotonic() - s > d)
        for _ in range(3):  # a resume may itself be killed; here it runs to the end
            if (out / "eval.json").exists():
                break
            if not (out / "config.yaml").exists():  # killed before anything was written
                res = run(*SMOKE, f"hydra.run.dir={out}", cwd=tmp_path)
                assert res.returncode == 0, res.stderr[-3000:]
            else:
                resume(out, tmp_path)
        assert_same_record(reference, out)
