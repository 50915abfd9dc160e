#!/usr/bin/env bash
# Install the optional theseus-ai extra (bilevel.NLSLayer, lower=nls) into the project's venv.
#
#   bash scripts/install_theseus.sh            # into .venv (create it with scripts/setup.sh)
#   VENV=/path/to/venv bash scripts/install_theseus.sh
#
# Why not `pip install theseus-ai`: theseus-ai 0.2.3 is an sdist whose setup.py imports torch
# (so it needs torch installed first and --no-build-isolation), and it depends on
# scikit-sparse, which only builds from source against SuiteSparse headers (libsuitesparse-dev)
# and Cython — absent on most machines, and its wheel build fails. scikit-sparse only backs
# theseus' CHOLMOD sparse solver; bilevel.NLSLayer uses the dense Cholesky / LU solvers. So:
# theseus-ai with --no-deps, then its other (pure-python) dependencies explicitly. theseus
# then warns once "Couldn't import skparse.cholmod" (bilevel silences it) and `pip check`
# reports scikit-sparse missing; both are expected.
#
# Idempotent: does nothing when theseus-ai 0.2.3 and its dependencies are already there.
# Never touches numpy, cvxpy or torch if torch is present (torch 2.13.0 is pinned otherwise).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="${VENV:-$root/.venv}"
py="$venv/bin/python"
if [ ! -x "$py" ]; then
  echo "[theseus] no venv at $venv: run scripts/setup.sh first" >&2
  exit 1
fi
THESEUS="theseus-ai==0.2.3"
DEPS=("torchlie==0.1.0" "torchkin==0.1.1" "semantic-version==2.10.0" "pybind11>=2.7.1"
      "numpy>=2" "scipy>=1.11")

have() {  # installed distribution versions, without importing theseus (slow)
  "$py" - "$@" <<'EOF'
import sys
from importlib.metadata import PackageNotFoundError, version
try:
    from packaging.requirements import Requirement
except ImportError:  # a bare venv: pip's vendored copy
    from pip._vendor.packaging.requirements import Requirement
for spec in sys.argv[1:]:
    req = Requirement(spec)
    try:
        if not req.specifier.contains(version(req.name), prereleases=True):
            sys.exit(1)
    except PackageNotFoundError:
        sys.exit(1)
EOF
}

if have "$THESEUS" "${DEPS[@]}" 2>/dev/null; then
  echo "[theseus] $THESEUS already installed in $venv"
else
  if ! have "torch" 2>/dev/null; then
    echo "[theseus] installing torch==2.13.0 first (theseus' setup.py imports it)"
    "$py" -m pip install -q "torch==2.13.0"
  fi
  echo "[theseus] installing $THESEUS (no deps, no build isolation) and its pure-python deps"
  "$py" -m pip install -q "setuptools>=68" wheel
  "$py" -m pip install -q --no-build-isolation --no-deps "$THESEUS"
  "$py" -m pip install -q "${DEPS[@]}"
fi
# Check: theseus imports and solves, numpy is still 2.x, cvxpy / cvxpylayers still import.
OMP_NUM_THREADS=1 "$py" - <<'EOF'
import importlib
import warnings

import numpy
import torch

with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    import theseus as th

assert int(numpy.__version__.split(".")[0]) >= 2, f"numpy {numpy.__version__} < 2"
x = th.Vector(tensor=torch.zeros(2, 3, dtype=torch.float64), name="x")
t = th.Vector(tensor=torch.ones(2, 3, dtype=torch.float64), name="t")
obj = th.Objective(dtype=torch.float64)
obj.add(th.Difference(x, t, th.ScaleCostWeight(torch.ones(1, 1, dtype=torch.float64))))
layer = th.TheseusLayer(th.GaussNewton(obj, linear_solver_cls=th.CholeskyDenseSolver))
values, _ = layer.forward({})
assert torch.allclose(values["x"], torch.ones(2, 3, dtype=torch.float64))
versions = f"theseus {th.__version__}, torch {torch.__version__}, numpy {numpy.__version__}"
try:
    import cvxpy
    importlib.import_module("cvxpylayers")

    versions += f", cvxpy {cvxpy.__version__}"
except ImportError:
    pass
print(f"[theseus] ok: {versions}")
EOF
