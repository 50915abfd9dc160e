"""The API reference builds from the docstrings (scripts/docs.sh, pdoc): the main pages exist,
every core module imports, and a missing optional extra (mujoco, theseus, ompl, onnx) only
leaves its own modules out."""

from __future__ import annotations

import os
import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
# modules that need an optional extra; everything else must import
OPTIONAL = ("blct.physics", "blct.baselines.rrtstar", "blct.controller.onnx_export",
            "bilevel.nls.theseus_layer")
PAGES = ("index.html", "bilevel.html", "bilevel/qp.html", "bilevel/qp/layer.html",
         "bilevel/qp/native.html", "bilevel/nls.html", "bilevel/rl/ppo.html",
         "bilevel/rl/policy.html", "bilevel/rl/envs.html", "blct.html", "blct/sim/simulator.html",
         "blct/lower/qp.html", "blct/envs/single.html", "blct/experiments/job.html",
         "blct/controller/controller.html", "blct/scenarios.html")


@pytest.mark.slow  # pdoc imports and renders every module; the imports without the extras are
# checked in the default tier by tests/test_theseus_optional.py and tests/test_packaging.py
def test_api_reference_builds_without_the_optional_extras(tmp_path: Path):
    blocked = tmp_path / "blocked"  # each optional extra, as if not installed
    for name in ("mujoco", "theseus", "ompl", "onnx", "onnxruntime"):
        (blocked / name).mkdir(parents=True)
        (blocked / name / "__init__.py").write_text(f"raise ImportError('{name} blocked')\n")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(blocked), str(ROOT)])}
    out = tmp_path / "api"
    res = subprocess.run(["bash", str(ROOT / "scripts" / "docs.sh"), str(out)], cwd=ROOT,
                         env=env, capture_output=True, text=True, timeout=900)
    assert res.returncode == 0, res.stderr[-3000:]
    for page in PAGES:
        assert (out / page).is_file(), page
    # a module that failed to import (not an attribute that pdoc cannot resolve statically,
    # such as a lazy ``__getattr__`` re-export: "... does not resolve: Error importing x.y")
    failed = re.findall(r"(?<!resolve: )(?:Error importing|Error loading|Cannot find spec for) "
                        r"([\w.]+)(?: \(from [^)]*\))?:\n", res.stderr)
    core = [m for m in failed if not m.startswith(OPTIONAL)]
    assert not core, res.stderr[-3000:]
    assert 'href="sim/simulator.html"' in (out / "blct" / "sim.html").read_text()  # its modules
