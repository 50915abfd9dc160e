"""DQCT scenarios: seeded corridor-map generators, fixed test sets, geodesic fields.

Three scenarios (docs/design.md §4.7): ``"left"`` and ``"right"`` turns and the ``"forward"``
bottleneck. Each instance is a :class:`Layout` (walls, start, goal, widths, generator
parameters, a solvability tag and a geodesic distance grid); :func:`stack` turns a list
of layouts into a :class:`LayoutBatch` of tensors for the batched simulator.

Two fixed test splits per scenario (:data:`SPLITS`): ``"standard"`` (the training
distribution's) and ``"hard"`` (near-limit widths, forced switches to single file; drawn
offline by :mod:`blct.scenarios.hard`). :func:`subset` tags an instance ``"wide"``,
``"reconfigure"`` or ``"narrow"`` by the formations its widths allow.

>>> import numpy as np
>>> from blct import scenarios
>>> lay = scenarios.generate("left", np.random.default_rng(0))
>>> batch = scenarios.stack(scenarios.test_set("left")[:4])
>>> hard = scenarios.test_set("left", split="hard")
>>> scenarios.subset(hard[0]) in scenarios.SUBSETS
True
"""

from blct.scenarios._common import REGIMES
from blct.scenarios.geodesic import (
    INFLATION,
    RESOLUTION,
    UNREACHABLE,
    compute_field,
    geodesic_distance,
)
from blct.scenarios.layout import TEAM, Layout, LayoutBatch, TeamGeometry, stack, team_boxes
from blct.scenarios.registry import (
    SCENARIOS,
    SPLITS,
    TEST_SET_SIZE,
    from_params,
    generate,
    grid_shape,
    hard_candidate_params,
    make_generator,
    sample_params,
    test_set,
    test_set_params,
    training_params,
    training_pool,
)
from blct.scenarios.subsets import SUBSETS, subset, subset_counts

__all__ = [
    "SCENARIOS",
    "SPLITS",
    "REGIMES",
    "SUBSETS",
    "TEST_SET_SIZE",
    "TEAM",
    "TeamGeometry",
    "Layout",
    "LayoutBatch",
    "stack",
    "team_boxes",
    "make_generator",
    "generate",
    "sample_params",
    "from_params",
    "grid_shape",
    "training_params",
    "training_pool",
    "test_set",
    "test_set_params",
    "hard_candidate_params",
    "subset",
    "subset_counts",
    "compute_field",
    "geodesic_distance",
    "RESOLUTION",
    "INFLATION",
    "UNREACHABLE",
]
