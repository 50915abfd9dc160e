"""The simulator's step as compiled per-environment code (numba): dynamics, reward,
observation and the lower level's context in two passes over the batch.

Why: with the geometry already compiled (:mod:`blct.model.kernels`), half of a batched torch
step at N ≈ 10³ was still glue — dozens of small tensor operations for saturation,
integration, geodesic lookups, frame changes, the reward and the concatenated
observation, each a separate pass over memory with its own dispatch cost. Here each
environment runs the *same formulas* as :mod:`blct.model.kinematics`, :meth:`DQCTSim.step`,
:meth:`DQCTSim.observe` and :func:`blct.lower.qp.constraint_rows` in scalar float64
code, reading its instance's walls (frames and corners precomputed once per pool, since
walls never move) and geodesic grid by index.

:class:`CompiledWorld` holds those per-pool arrays and calls the kernels; the simulator
uses it on CPUs when numba is importable and keeps the torch path (the reference these are
tested against in ``tests/test_sim_compiled.py``) for GPUs and ``kernel="torch"``. With
``torch.set_num_threads(k)``, k > 1, both passes split the batch over numba threads
(:func:`bilevel._numba.launch`).

This module is the entry point that keeps the old names importable; the code lives in
:mod:`blct.sim.world_kernels` (step, observation, context), :mod:`blct.sim.locomote_kernel`
(the locomotion model), :mod:`blct.sim.check_kernel` (state validity) and
:mod:`blct.sim.compiled_world` (the per-pool arrays and the calls).
"""

from __future__ import annotations

from blct.sim.check_kernel import _first_bad_row, first_invalid
from blct.sim.compiled_world import CompiledWorld, saturation_rescale
from blct.sim.locomote_kernel import _locomote_range, locomote_batch, locomote_batch_parallel
from blct.sim.observation import GEODESIC_EPS, GEODESIC_FLAT, GOAL_OBS_MAX
from blct.sim.world_kernels import (
    _geodesic,
    _observe_context_range,
    _own_frame_velocity,
    _step_range,
    _team_frames,
    _wrap,
    observe_context_batch,
    observe_context_parallel,
    step_batch,
    step_batch_parallel,
)

__all__ = [
    "GEODESIC_EPS", "GEODESIC_FLAT", "GOAL_OBS_MAX", "CompiledWorld", "_first_bad_row",
    "_geodesic", "_locomote_range", "_observe_context_range", "_own_frame_velocity",
    "_step_range", "_team_frames", "_wrap", "first_invalid", "locomote_batch",
    "locomote_batch_parallel", "observe_context_batch", "observe_context_parallel",
    "saturation_rescale", "step_batch", "step_batch_parallel",
]
