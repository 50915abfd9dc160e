"""The onboard controller: one team at 10 Hz from a checkpoint or an ONNX actor, and the
evaluation that drives every world through it.
"""

from blct.controller.actor import Actor, actor_from_state, read_checkpoint
from blct.controller.controller import (
    BACKENDS,
    CERTIFIED,
    FALLBACKS,
    SOLVER,
    STOPPED,
    SUPPORTED_LOWER,
    Controller,
)
from blct.controller.errors import ControllerError
from blct.controller.evaluation import (
    EvaluateController,
    OnboardEvaluation,
    evaluate_controller,
    onboard_evaluation,
)
from blct.controller.kernels import decide_batch, prepare_batch, project_batch
from blct.controller.maps import MapArrays, layout_from_walls, map_arrays, ray_directions
from blct.controller.onnx_export import DEPLOY_INSTALL, export_onnx, onnx_session

__all__ = [
    "BACKENDS",
    "FALLBACKS",
    "CERTIFIED",
    "STOPPED",
    "SOLVER",
    "DEPLOY_INSTALL",
    "ControllerError",
    "decide_batch",
    "prepare_batch",
    "project_batch",
    "MapArrays",
    "layout_from_walls",
    "map_arrays",
    "ray_directions",
    "Actor",
    "read_checkpoint",
    "actor_from_state",
    "Controller",
    "EvaluateController",
    "OnboardEvaluation",
    "onboard_evaluation",
    "evaluate_controller",
    "SUPPORTED_LOWER",
    "export_onnx",
    "onnx_session",
]
