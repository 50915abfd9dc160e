"""The actor as an ONNX model and its ONNX Runtime session (the optional ``deploy``
extra: imported only here, on use)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from blct.controller.actor import Actor, read_checkpoint

DEPLOY_INSTALL = 'pip install -e ".[deploy]"  (or: pip install onnx==1.23.2 onnxruntime==1.31.1)'


def _require_onnx() -> tuple[Any, Any]:
    try:
        import onnx
        import onnxruntime
    except ImportError as exc:
        raise ImportError(f"the ONNX path needs the optional deploy extra: {DEPLOY_INSTALL}"
                          f" ({exc})") from exc
    return onnx, onnxruntime


def export_onnx(actor: Actor | str | Path, path: str | Path | None = None) -> bytes:
    """The actor's mean ``net(obs) · action_scale`` as an ONNX model (input ``obs (B, D)``
    float32, output ``mean (B, 5)``), built node by node (Gemm, Tanh, Mul; opset 17).
    ``actor``: an :class:`Actor` or a run folder / checkpoint. Writes ``path`` if given;
    returns the serialised model."""
    onnx, _ = _require_onnx()
    from onnx import TensorProto, helper, numpy_helper

    if not isinstance(actor, Actor):
        actor = read_checkpoint(actor)[1]
    inits, nodes = [], []
    x = "obs"
    for i, (w, b) in enumerate(actor.weights):
        inits += [numpy_helper.from_array(w.astype(np.float32), f"W{i}"),
                  numpy_helper.from_array(b.astype(np.float32), f"b{i}")]
        out = f"h{i}"
        nodes.append(helper.make_node("Gemm", [x, f"W{i}", f"b{i}"], [out], transB=1))
        if i < len(actor.weights) - 1:
            nodes.append(helper.make_node("Tanh", [out], [f"a{i}"]))
            out = f"a{i}"
        x = out
    inits.append(numpy_helper.from_array(actor.action_scale.astype(np.float32), "scale"))
    nodes.append(helper.make_node("Mul", [x, "scale"], ["mean"]))
    D = actor.sizes[0]
    graph = helper.make_graph(
        nodes, "blct_actor",
        [helper.make_tensor_value_info("obs", TensorProto.FLOAT, ["batch", D])],
        [helper.make_tensor_value_info("mean", TensorProto.FLOAT, ["batch", 5])], inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)],
                              producer_name="blct.controller")
    model.ir_version = 8
    onnx.checker.check_model(model)
    data = model.SerializeToString()
    if path is not None:
        Path(path).write_bytes(data)
    return data


def onnx_session(model: bytes | str | Path, threads: int = 1) -> Any:
    """An ONNX Runtime CPU session of an exported actor on ``threads`` threads."""
    _, ort = _require_onnx()
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    src = model if isinstance(model, bytes) else str(model)
    return ort.InferenceSession(src, opts, providers=["CPUExecutionProvider"])
