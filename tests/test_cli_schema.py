"""The whole command-line schema of ``examples/dqct.py``, property-based (issue 28): hypothesis
draws overrides for the composed configuration's keys — values of the right type (each
key's default, under any choice of the config groups) and of the wrong one (a string for
a number, a number for a flag, a scalar for a list, NaN and inf for a float, a list for a
scalar, a name that is not a choice) — and checks that every invalid one is refused as the
script refuses (exit 2: :class:`~blct.run_config.ConfigError` or the unknown-key
check), naming the key, and that every valid one composes and validates, with nothing
written. In-process: the functions the script calls (``unknown_command_line_keys``,
``compose``, ``prepare``), in that order; two real runs of the script check the exit status
and that no folder or file is left.

Profiles (tests/conftest.py): ``dev`` by default (15 examples), ``long`` on demand
(``HYPOTHESIS_PROFILE=long``; its figures are in docs/runs.md).
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import given  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from blct import scenarios  # noqa: E402
from blct.config import ROBOTS  # noqa: E402
from blct.experiments.job import compose, prepare, unknown_command_line_keys  # noqa: E402
from blct.model.locomotion import PRESETS  # noqa: E402
from blct.run_config import ConfigError  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
#: Keys left out of the draw: paths (checked when read: a missing checkpoint is exit 1,
#: tests/test_pipeline.py), and the device (cuda's validity depends on the machine).
SKIPPED = ("checkpoint", "resume", "device")


def leaves(cfg: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """Every non-mapping value of a composed configuration, by dotted key."""
    out: dict[str, Any] = {}
    for key, value in cfg.items():
        if isinstance(value, dict):
            out.update(leaves(value, f"{prefix}{key}."))
        else:
            out[prefix + key] = value
    return out


def hydra_value(value: Any) -> str:
    """``value`` as Hydra's override grammar reads it back."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if value is None:
        return "null"
    if isinstance(value, float):
        return "nan" if math.isnan(value) else ("inf" if value == math.inf else
                                                "-inf" if value == -math.inf else repr(value))
    if isinstance(value, list | tuple):
        return "[" + ",".join(hydra_value(v) for v in value) + "]"
    return str(value)


def wrong_values(default: Any) -> list[Any]:
    """Values of the wrong type (or a float that is not finite) for a key whose default is
    ``default``: each must be refused."""
    text = "not_a_valid_value"
    if isinstance(default, bool):
        return [text, 2, 0.5, [True]]
    if isinstance(default, int):
        return [text, 1.5, True, [default]]
    if isinstance(default, float):
        return [text, [default], math.nan, math.inf, -math.inf, True]
    if isinstance(default, list | tuple):
        return [text, 7, [text], []] if default and not isinstance(default[0], str) else \
            [text, 7, [text]]
    if isinstance(default, str):
        return [text, 3, [default]]
    return [text, [1]]  # a None default (an optional number)


#: A group selection: (override, its composed default config's leaves) - composed once each.
GROUPS = {"scenario": [f"+scenario={s}" for s in scenarios.SCENARIOS],
          "lower": ["lower=qp", "lower=none"],
          "train": ["train=default", "train=smoke"],
          "robot": [f"robot={r}" for r in ROBOTS],
          "locomotion": [f"locomotion={p}" for p in PRESETS]}
_SCHEMAS: dict[tuple[str, ...], dict[str, Any]] = {}


def schema(selection: tuple[str, ...]) -> dict[str, Any]:
    if selection not in _SCHEMAS:
        _SCHEMAS[selection] = {k: v for k, v in leaves(compose(list(selection))).items()
                               if k not in SKIPPED}
    return _SCHEMAS[selection]


def outcome(overrides: list[str]) -> tuple[int, str]:
    """What ``examples/dqct.py <overrides>`` does before it writes anything: 2 and the
    message for a refused command line, 0 for one that validates (then it would run)."""
    if (unknown := unknown_command_line_keys(overrides)) is not None:
        return 2, unknown
    cfg = compose(overrides)  # a drawn value never breaks Hydra's grammar
    try:
        prepare(cfg, overrides)
    except ConfigError as exc:
        return 2, str(exc)
    return 0, ""


@st.composite
def command_lines(draw: st.DrawFn) -> tuple[list[str], list[str]]:
    """A command line (group selections, then 1-3 ``key=value`` overrides) and the keys
    given an invalid value."""
    selection = tuple(draw(st.sampled_from(GROUPS[g])) for g in GROUPS
                      if g == "scenario" or draw(st.booleans()))
    keys = schema(selection)
    chosen = draw(st.lists(st.sampled_from(sorted(keys)), min_size=1, max_size=3, unique=True))
    overrides, invalid = list(selection), []
    for key in chosen:
        if draw(st.booleans()):
            value = keys[key]  # the composed default: valid by construction
        else:
            value = draw(st.sampled_from(wrong_values(keys[key])))
            invalid.append(key)
        overrides.append(f"{key}={hydra_value(value)}")
    if draw(st.integers(0, 5)) == 0:  # a misspelt key
        key = draw(st.sampled_from(sorted(keys)))
        overrides.append(f"{key}x=1")
        invalid.append(key + "x")
    return overrides, invalid


@given(command_lines())
def test_every_override_is_validated_or_refused_by_name(tmp_path_factory, line):
    overrides, invalid = line
    cwd = tmp_path_factory.mktemp("cwd")
    here = os.getcwd()
    os.chdir(cwd)
    try:
        rc, message = outcome(overrides)
    finally:
        os.chdir(here)
    if invalid:
        assert rc == 2, (overrides, "accepted")
        assert any(k.rsplit(".", 1)[-1] in message for k in invalid), (overrides, message)
    else:
        assert rc == 0, (overrides, message)
    assert not any(cwd.iterdir()), (overrides, "wrote", list(cwd.iterdir()))


@pytest.mark.parametrize("override", ["train.num_envs=many", "sim.dt=nan"])
def test_the_script_exits_2_and_writes_nothing(tmp_path: Path, override: str):
    """The command itself, on two invalid overrides: exit 2, a message naming the key, no
    traceback, and no folder or file anywhere under its working directory."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    res = subprocess.run(
        [sys.executable, str(ROOT / "examples" / "dqct.py"), "+scenario=left", override,
         f"hydra.run.dir={tmp_path / 'run'}"],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    key = override.split("=")[0].rsplit(".", 1)[-1]
    assert res.returncode == 2, res.stderr[-2000:]
    assert key in res.stderr and "Traceback" not in res.stderr, res.stderr[-2000:]
    assert not any(tmp_path.iterdir()), list(tmp_path.rglob("*"))
