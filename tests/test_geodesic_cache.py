"""The on-disk cache of geodesic fields: same values, keyed by content, corrupt files rebuilt.

Every test points ``BLCT_CACHE`` at its own ``tmp_path`` (the suite never touches the
user's ``~/.cache/blct``; ``conftest.py`` also sets it for the whole session).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from blct import scenarios
from blct.scenarios import geodesic, geodesic_cache
from blct.scenarios.geodesic import build_field, compute_field, field_key
from blct.scenarios.geodesic_cache import cache_dir


@pytest.fixture
def cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.setenv("BLCT_CACHE", str(tmp_path / "cache"))
    return tmp_path / "cache" / "geodesic"


def inputs(k: int = 0) -> tuple:
    """The arguments compute_field gets for test instance ``k`` of ``left`` (no field built)."""
    lay = scenarios.from_params(scenarios.test_set_params("left")[k], with_field=False)
    return lay.walls, lay.goal, lay.field_origin, lay.field.shape


def files(folder: Path) -> list[Path]:
    return sorted(folder.glob("*.f32")) if folder.is_dir() else []


def test_cached_field_equals_the_built_one_and_is_read_back(cache, monkeypatch):
    args = inputs(0)
    built = build_field(*args)
    first = compute_field(*args)  # miss: built and stored
    assert first.dtype == np.float32 and np.array_equal(first, built)
    assert len(files(cache)) == 1
    monkeypatch.setattr(geodesic, "build_field", lambda *a, **k: pytest.fail("not cached"))
    again = compute_field(*args)  # hit: read back, bit for bit
    assert np.array_equal(again, built) and again.flags.writeable


def test_layouts_read_back_from_the_cache_equal_freshly_built_fields(cache):
    params = scenarios.test_set_params("left")[:3]
    for p in params:
        cold = scenarios.from_params(p)  # built and stored
        warm = scenarios.from_params(p)  # read back
        assert np.array_equal(cold.field, warm.field)
        walls, goal, origin, shape = cold.walls, cold.goal, cold.field_origin, cold.field.shape
        assert np.array_equal(warm.field, build_field(walls, goal, origin, shape))
    assert len(files(cache)) == 3


@pytest.mark.parametrize("damage", ["truncate", "flip", "garbage", "empty", "shape"])
def test_a_corrupt_file_is_detected_rebuilt_and_rewritten(cache, damage):
    args = inputs(1)
    built = compute_field(*args)
    (path,) = files(cache)
    blob = bytearray(path.read_bytes())
    if damage == "truncate":
        blob = blob[: len(blob) // 2]
    elif damage == "flip":
        blob[-7] ^= 0x10  # one bit of one value: still loadable, wrong digest
    elif damage == "garbage":
        blob = bytearray(b"not a field" * 10)
    elif damage == "empty":
        blob = bytearray()
    else:  # a valid file of another shape under this key
        other = np.zeros((3, 4), dtype=np.float32)
        geodesic_cache._write_cached(path, other)
        blob = bytearray(path.read_bytes())
    path.write_bytes(bytes(blob))
    rebuilt = compute_field(*args)
    assert np.array_equal(rebuilt, built)
    assert geodesic_cache._read_cached(path, built.shape) is not None  # rewritten, verifies again


def test_the_key_follows_every_input_and_the_code_version(monkeypatch):
    walls, goal, origin, shape = inputs(2)
    base = field_key(walls, goal, origin, shape, 0.05, 0.15, 4)
    assert base == field_key(walls.copy(), list(goal), tuple(origin), tuple(shape), 0.05, 0.15, 4)
    moved = walls.copy()
    moved[0, 0] += 1e-9
    variants = [
        field_key(moved, goal, origin, shape, 0.05, 0.15, 4),
        field_key(walls, goal + [1e-9, 0], origin, shape, 0.05, 0.15, 4),
        field_key(walls, goal, origin + [0, 1e-9], shape, 0.05, 0.15, 4),
        field_key(walls, goal, origin, (shape[0] + 1, shape[1]), 0.05, 0.15, 4),
        field_key(walls, goal, origin, shape, 0.04, 0.15, 4),
        field_key(walls, goal, origin, shape, 0.05, 0.16, 4),
        field_key(walls, goal, origin, shape, 0.05, 0.15, 3),
    ]
    assert len({base, *variants}) == 1 + len(variants)
    monkeypatch.setattr(geodesic, "FIELD_VERSION", geodesic.FIELD_VERSION + 1)
    geodesic._code_digest.cache_clear()
    try:
        assert field_key(walls, goal, origin, shape, 0.05, 0.15, 4) != base
    finally:
        monkeypatch.undo()
        geodesic._code_digest.cache_clear()
    assert field_key(walls, goal, origin, shape, 0.05, 0.15, 4) == base


@pytest.mark.parametrize("value", ["off", "0", "none", ""])
def test_the_cache_can_be_switched_off(tmp_path, monkeypatch, value):
    monkeypatch.setenv("BLCT_CACHE", value)
    monkeypatch.setenv("HOME", str(tmp_path))
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cache_dir() is None
    args = inputs(3)
    assert np.array_equal(compute_field(*args), build_field(*args))
    assert not any(tmp_path.rglob("*.f32"))


def test_default_location_is_the_user_cache(tmp_path, monkeypatch):
    monkeypatch.delenv("BLCT_CACHE", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cache_dir() == tmp_path / "xdg" / "blct" / "geodesic"
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert cache_dir() == tmp_path / "home" / ".cache" / "blct" / "geodesic"


def test_an_unwritable_cache_only_costs_the_rebuild(tmp_path, monkeypatch):
    blocker = tmp_path / "a-file"
    blocker.write_text("the cache folder cannot be created under a file")
    monkeypatch.setenv("BLCT_CACHE", str(blocker))
    args = inputs(4)
    assert np.array_equal(compute_field(*args), build_field(*args))
    assert blocker.read_text().startswith("the cache folder")


def test_build_errors_are_not_cached(cache):
    walls, goal, origin, shape = inputs(0)
    with pytest.raises(ValueError, match="outside the grid"):
        compute_field(walls, goal + 100.0, origin, shape)
    assert files(cache) == []
