"""The simulator's and lower level's compiled kernels keep their numba cache honest like
the controller's (tests/test_controller.py tests the mechanism): each module's stamp lists
the files its kernels inline, so editing one of them drops the stale machine code. A first
run says that it compiles (:func:`on_first_compile`), a run from the cache says nothing."""

from __future__ import annotations

import importlib
from pathlib import Path

import pytest

from bilevel._numba import AVAILABLE
from blct.model.kernel_cache import kernel_sources, on_first_compile

# module -> files (besides itself and bilevel/_numba.py) its kernels inline or read
EXPECTED = {
    "blct.sim.world_kernels": {"row_kernels.py", "rows.py", "box_kernels.py", "observation.py"},
    "blct.sim.locomote_kernel": {"world_kernels.py", "box_kernels.py"},
    "blct.lower.row_kernels": {"box_kernels.py"},
    "blct.model.box_kernels": set(),
    "blct.sim.check_kernel": set(),
}


@pytest.mark.skipif(not AVAILABLE, reason="numba is not installed")
@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_each_kernel_module_watches_the_files_it_inlines(name: str):
    module = importlib.import_module(name)
    here = Path(module.__file__).resolve()
    files = {p.name for p in kernel_sources(vars(module))}
    assert files >= {here.name, "_numba.py", *EXPECTED[name]}
    stamp = here.parent / "__pycache__" / f"{here.stem}.deps"
    if stamp.is_file():  # written at import where the package folder is writable
        listed = {line.split(":")[0].rsplit("/", 1)[-1] for line in stamp.read_text().split("\n")}
        assert listed == files


KERNELS = """
from numba import njit


@njit(cache=True)
def cached(x):
    return x + 1


@njit
def uncached(x):
    return x * 2
"""


def _load(path: Path, name: str):
    import importlib.util

    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.skipif(not AVAILABLE, reason="numba is not installed")
def test_a_first_compile_is_announced_once_and_a_cache_hit_not_at_all(tmp_path: Path):
    path = tmp_path / "kernels_under_test.py"
    path.write_text(KERNELS)
    calls: list[int] = []
    first = _load(path, "kernels_under_test_a")
    with on_first_compile(lambda: calls.append(1)):
        assert first.uncached(2) == 4  # no on-disk cache: compiles every run, not announced
        assert calls == []
        assert first.cached(1) == 2 and first.cached(2.5) == 3.5  # two compiles, one line
    assert calls == [1]
    second = _load(path, "kernels_under_test_b")  # a new dispatcher: what a new process sees
    with on_first_compile(lambda: calls.append(2)):
        assert second.cached(1) == 2  # loaded from the cache that the first compile wrote
    assert calls == [1]
    assert any((tmp_path / "__pycache__").glob("kernels_under_test.*.nbi"))
