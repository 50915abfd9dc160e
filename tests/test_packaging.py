"""An installed copy (a wheel, not this checkout) carries its configuration and never
reaches for the repository: no ``examples/``, no root derived from ``__file__``. The
distribution ``bilevel`` is the library: its core dependencies are the library's alone, and
``import bilevel`` works where the application's stack (the ``blct`` extra) is missing."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap
import zipfile
from pathlib import Path

import pytest

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib  # type: ignore[no-redef]

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    """A wheel built from a copy of the tracked files (no ``build/`` left in the checkout)."""
    tmp = tmp_path_factory.mktemp("wheel")
    files = subprocess.run(["git", "ls-files", "-co", "--exclude-standard"], cwd=ROOT,
                           capture_output=True, text=True, check=True).stdout.split()
    src = tmp / "src"
    for name in files:
        if (ROOT / name).is_symlink():  # blct/conf, acrl/conf -> configs/...
            (src / name).parent.mkdir(parents=True, exist_ok=True)
            (src / name).symlink_to(os.readlink(ROOT / name))
        elif (ROOT / name).is_file():
            (src / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ROOT / name, src / name)
    res = subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps",
                          "--no-build-isolation", "-w", str(tmp / "dist"), str(src)],
                         capture_output=True, text=True)
    assert res.returncode == 0, res.stderr[-2000:]
    return next((tmp / "dist").glob("*.whl"))


def test_configs_is_the_one_source_of_the_configuration():
    """The files users edit are configs/dqct and configs/acrl; the packages' conf folders
    are links to them, not copies."""
    for pkg, folder in (("blct", "dqct"), ("acrl", "acrl")):
        link = ROOT / pkg / "conf"
        assert link.is_symlink() and link.resolve() == (ROOT / "configs" / folder).resolve()
    assert (ROOT / "configs" / "dqct" / "dqct.yaml").is_file()
    assert (ROOT / "configs" / "acrl" / "acrl.yaml").is_file()


def test_wheel_carries_the_configuration(wheel: Path):
    names = set(zipfile.ZipFile(wheel).namelist())
    configs = sorted(p.relative_to(ROOT / "configs").as_posix()
                     for p in (ROOT / "configs").rglob("*") if p.is_file())
    shipped = {"dqct": "blct/conf", "acrl": "acrl/conf"}
    for rel in configs:
        top, _, rest = rel.partition("/")
        if top in shipped:  # every configuration file, under its package's name
            assert f"{shipped[top]}/{rest}" in names, rel
    for name in ("blct/conf/dqct.yaml", "blct/conf/sim/default.yaml",
                 "blct/conf/locomotion/go1.yaml", "acrl/conf/task/hc_o.yaml",
                 "blct/data/solvability.json", "bilevel/py.typed", "blct/py.typed"):
        assert name in names, name
    assert not any(n.startswith(("examples/", "tests/", "configs/")) for n in names)


@pytest.fixture(scope="module")
def installed(wheel: Path, tmp_path_factory) -> Path:
    """The wheel installed (without its dependencies, which this venv has) into a folder
    that is put first on ``PYTHONPATH``."""
    target = tmp_path_factory.mktemp("installed") / "site"
    res = subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps",
                          "--target", str(target), str(wheel)], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr[-2000:]
    assert not (target / "blct" / "conf").is_symlink()  # real files in the installed copy
    return target


def test_installed_copy_composes_and_resolves_paths_from_the_working_directory(
    installed: Path, tmp_path: Path
):
    target = installed
    code = (
        "import blct, blct.conf, blct.experiments.job, blct.experiments.checkpoints, pathlib;"
        f"assert pathlib.Path(blct.__file__).is_relative_to({str(target)!r}), blct.__file__;"
        f"assert pathlib.Path(blct.conf.__file__).is_relative_to({str(target)!r});"
        "c = blct.experiments.job.compose(['+scenario=left', 'train=smoke']);"
        "assert c['train']['total_steps'] == 1024 and c['scenario']['name'] == 'left';"
        "print(blct.experiments.checkpoints.ensure_checkpoint('blct', 'left', 'mine.pt',"
        " train_missing=False) if pathlib.Path('mine.pt').exists() else 'ok')"
    )
    (tmp_path / "mine.pt").write_bytes(b"x")
    env = {**os.environ, "PYTHONPATH": str(target)}
    res = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env,
                         capture_output=True, text=True)
    assert res.returncode == 0, res.stderr[-2000:]
    assert res.stdout.strip() == "mine.pt"  # relative to the working directory


@pytest.mark.slow  # the installed copy compiles its numba kernels afresh (its own cache)
def test_installed_copy_trains_and_evaluates_a_composed_config(installed: Path, tmp_path: Path):
    code = textwrap.dedent("""
        import json, pathlib, sys
        import blct
        from blct.experiments.job import compose, run_job
        cfg = compose(["+scenario=left", "train=smoke", "train.total_steps=256",
                       "train.val_instances=1", "scenario.pool_size=2", "eval.instances=2",
                       "eval.worlds=[ideal]", "eval.splits=[standard]", "eval.gif=false"])
        out = run_job(cfg, pathlib.Path("run"))
        assert pathlib.Path(blct.__file__).is_relative_to(sys.argv[1]), blct.__file__
        print(json.dumps({"instances": out["eval"]["instances"], "run_dir": out["run_dir"]}))
    """)
    env = {**os.environ, "PYTHONPATH": str(installed)}
    res = subprocess.run([sys.executable, "-c", code, str(installed)], cwd=tmp_path, env=env,
                         capture_output=True, text=True, timeout=900)
    assert res.returncode == 0, res.stderr[-3000:]
    assert json.loads(res.stdout.strip().splitlines()[-1]) == {"instances": 2, "run_dir": "run"}
    for name in ("config.yaml", "metrics.csv", "eval.json", "checkpoints/last.pt"):
        assert (tmp_path / "run" / name).is_file(), name
    assert "run folder: run" in (tmp_path / "run" / "dqct.log").read_text()  # in-process too


def test_packages_never_reach_for_the_repository():
    for pkg in ("bilevel", "blct"):
        for path in (ROOT / pkg).rglob("*.py"):
            text = path.read_text()
            for pattern in ('/ "examples"', '"examples" /', '"examples/'):
                assert pattern not in text, (path, pattern)


def test_build_output_is_ignored():
    ignored = subprocess.run(["git", "check-ignore", "build/", "x.egg-info/", ".hypothesis/"],
                             cwd=ROOT, capture_output=True, text=True).stdout.split()
    assert ignored == ["build/", "x.egg-info/", ".hypothesis/"]


# what only the application imports (blct, acrl, examples/): the `blct` extra
APPLICATION = ("gymnasium", "hydra-core", "omegaconf", "matplotlib", "tensorboard", "tqdm",
               "imageio", "pyyaml")
LIBRARY = ("torch", "numpy", "scipy", "numba", "cvxpy", "cvxpylayers", "clarabel")


def _name(requirement: str) -> str:
    return requirement.split(";")[0].split("[")[0].split("=")[0].split("<")[0].split(">")[0] \
        .strip().lower()


def test_the_distribution_is_the_library_and_its_dependencies_are_the_librarys():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert project["name"] == "bilevel"
    core = {_name(r) for r in project["dependencies"]}
    assert core == set(LIBRARY), core
    app = {_name(r) for r in project["optional-dependencies"]["blct"]}
    assert set(APPLICATION) - {"omegaconf"} <= app  # omegaconf comes with hydra-core


def test_setup_installs_the_application_extra():
    setup = (ROOT / "scripts" / "setup.sh").read_text()
    assert '-e ".[blct,dev,sweep,baselines,stats]"' in setup


BLOCKED_IMPORT = textwrap.dedent("""
    import importlib.abc, pkgutil, sys
    BLOCKED = {"gymnasium", "hydra", "omegaconf", "matplotlib", "tensorboard", "tqdm",
               "imageio", "yaml", "blct", "acrl", "examples"}

    class Block(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] in BLOCKED:
                raise ImportError(f"blocked: {name}")
            return None

    sys.meta_path.insert(0, Block())
    for name in BLOCKED:
        sys.modules.pop(name, None)
    import torch
    import bilevel
    from bilevel import QP, QPLayer
    for mod in pkgutil.walk_packages(bilevel.__path__, "bilevel."):
        __import__(mod.name)
    y = torch.tensor([[3.0, -0.5], [0.2, -4.0]], dtype=torch.float64)
    G = torch.cat([torch.eye(2), -torch.eye(2)]).double()
    qp = QP.least_squares(torch.eye(2).double(), y, G, torch.ones(4, dtype=torch.float64))
    z, info = QPLayer("native", "implicit")(qp)
    assert bool((info.status == 0).all()) and torch.allclose(z, y.clamp(-1, 1)), z
    loaded = sorted(m for m in sys.modules if m.split(".")[0] in BLOCKED)
    assert not loaded, loaded
    print("ok")
""")


def test_the_library_imports_and_solves_without_the_application_stack():
    res = subprocess.run([sys.executable, "-c", BLOCKED_IMPORT], cwd=ROOT,
                         env={**os.environ, "PYTHONPATH": str(ROOT)},
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    assert res.stdout.strip().endswith("ok")


def test_the_library_never_imports_the_application_or_the_examples():
    for path in (ROOT / "bilevel").rglob("*.py"):
        for line in path.read_text().splitlines():
            words = line.split()
            if words[:1] in (["import"], ["from"]) and len(words) > 1:
                assert words[1].split(".")[0] not in ("blct", "acrl", "examples"), (path, line)
