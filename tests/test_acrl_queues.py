"""The ACRL training queues (``scripts/acrl/*.sh``, behind ``results/acrl``) parse as bash,
run from the repository root wherever they are called from, and train through
``examples/acrl.py`` with the settings docs/acrl.md states."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
QUEUES = sorted((ROOT / "scripts" / "acrl").glob("*.sh"))


def test_the_four_queues_are_there():
    assert [q.name for q in QUEUES] == ["queue.sh", "queue_200k.sh", "queue_more.sh",
                                        "queue_rl2.sh"]


@pytest.mark.skipif(shutil.which("bash") is None, reason="needs bash")
@pytest.mark.parametrize("queue", QUEUES, ids=lambda q: q.name)
def test_queue_parses_and_trains_through_examples_acrl(queue):
    subprocess.run(["bash", "-n", str(queue)], check=True)
    text = queue.read_text()
    assert 'cd "$(dirname "$0")/../.."' in text  # scripts/acrl/ -> the repository root
    assert "examples/acrl.py" in text and "nice -n 10" in text
    assert "num_envs=16 train.num_steps=128 threads=1" in text
