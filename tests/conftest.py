"""Shared pytest configuration: the geodesic cache of the session, hypothesis profiles.

Hypothesis profiles of the property-based suites (``HYPOTHESIS_PROFILE``): ``dev`` (the
default, what ``bash scripts/test.sh`` runs: a short search that keeps the test command in
minutes), ``ci`` (``.ci/run``: the deeper search CI has time for), ``long`` (on demand):

    HYPOTHESIS_PROFILE=long .venv/bin/python -m pytest tests/test_qp_fuzz.py tests/test_sim_fuzz.py
"""

from __future__ import annotations

import atexit
import os
import shutil
import tempfile

# Geodesic fields are cached on disk (blct.scenarios.geodesic): the suite, its subprocesses
# and its xdist workers (started after this runs, they inherit the variable) share one cache
# of their own, never the user's ~/.cache/blct. Its writes are atomic (a rename).
if "BLCT_TEST_CACHE" not in os.environ:
    os.environ["BLCT_TEST_CACHE"] = tempfile.mkdtemp(prefix="blct-test-cache-")
    atexit.register(shutil.rmtree, os.environ["BLCT_TEST_CACHE"], ignore_errors=True)
os.environ["BLCT_CACHE"] = os.environ["BLCT_TEST_CACHE"]

# MuJoCo reads its GL backend (MUJOCO_GL) once, at its first import, which a test module may
# do before any blct code runs: pick it now, as blct.physics.require_mujoco would (headless:
# egl where libEGL is found, else osmesa), so the rendering tests see the same GL as a run.
from blct.physics import choose_gl  # noqa: E402

choose_gl()

try:
    from hypothesis import HealthCheck, settings
except ImportError:  # hypothesis is a dev extra; the fuzz suites skip without it
    settings = None

if settings is not None:
    common = dict(deadline=None, suppress_health_check=[HealthCheck.too_slow],
                  derandomize=False, print_blob=True)
    settings.register_profile("dev", max_examples=15, **common)
    settings.register_profile("ci", max_examples=60, **common)
    settings.register_profile("long", max_examples=2000, **common)
    settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "dev"))
