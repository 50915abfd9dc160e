"""Shared pytest configuration: hypothesis profiles for the property-based suites.

``ci`` (the default) keeps the fuzz suites bounded so the whole test command stays well
under its time budget; ``long`` is the on-demand profile for a deeper search:

    HYPOTHESIS_PROFILE=long .venv/bin/python -m pytest tests/test_qp_fuzz.py tests/test_sim_fuzz.py
"""

from __future__ import annotations

import atexit
import os
import shutil
import tempfile

# Geodesic fields are cached on disk (blct.scenarios.geodesic): the suite, its subprocesses
# included, uses a cache of its own, never the user's ~/.cache/blct.
_CACHE = tempfile.mkdtemp(prefix="blct-test-cache-")
os.environ["BLCT_CACHE"] = _CACHE
atexit.register(shutil.rmtree, _CACHE, ignore_errors=True)

try:
    from hypothesis import HealthCheck, settings
except ImportError:  # hypothesis is a dev extra; the fuzz suites skip without it
    settings = None

if settings is not None:
    common = dict(deadline=None, suppress_health_check=[HealthCheck.too_slow],
                  derandomize=False, print_blob=True)
    settings.register_profile("ci", max_examples=60, **common)
    settings.register_profile("long", max_examples=2000, **common)
    settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))
