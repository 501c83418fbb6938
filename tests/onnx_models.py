"""Hand-built ONNX actors for the runtime's tests: the graph contract with outputs that are known in advance.

`write_linear_actor` writes acceleration = scale * (target - position), the first three self features, as an exported
swarmnav actor (the contract's inputs, output and metadata), built with onnx.helper in milliseconds: a model whose
every setpoint a test can predict, or, through the keyword arguments, one that breaks the contract in one way.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from swarmnav.runtime.graph import EDGE_DIM, EDGE_FEATURES, GRAPH_SCHEMA_VERSION, NODE_DIM, NODE_FEATURES, SELF_FEATURES

METADATA = {
    "observation_schema": GRAPH_SCHEMA_VERSION, "k": "24", "sensor_range_m": "2.0", "a_max_mps2": "2.0",
    "v_max_mps": "1.5", "dt_s": "0.1", "arena_size_m": "[6.0, 6.0, 2.0]", "self_features": json.dumps(list(SELF_FEATURES)),
    "node_features": json.dumps(list(NODE_FEATURES)), "edge_features": json.dumps(list(EDGE_FEATURES)),
    "algorithm": "linear", "source_sha256": "0" * 64, "evaluation": "{}",
}  # fmt: skip


def write_linear_actor(
    path: str | Path,
    *,
    scale: float = 1.0,
    nan_on_negative_velocity: bool = False,
    metadata: dict | None = None,
    drop_metadata: tuple[str, ...] = (),
    k: int = 24,
    self_dim: int = 6,
    input_names: tuple[str, ...] = ("self_features", "node_features", "edge_features", "mask"),
    mask_type: int = TensorProto.BOOL,
    output_name: str = "acceleration",
    output_dims: int = 3,
    output_type: int = TensorProto.FLOAT,
    declared_output_dims: int | None = None,
    reshape_to: tuple[int, ...] | None = None,
) -> Path:
    """acceleration = scale * self_features[:, 0:3] (the target offset); with ``nan_on_negative_velocity`` plus
    0 * sqrt(v), which is NaN for any negative velocity component (and 0 otherwise: a dry run on zeros passes);
    with ``reshape_to`` the output reshaped to that fixed shape (which fails at run time for other batch sizes)."""
    s_name, n_name, e_name, m_name = input_names
    inputs = [
        helper.make_tensor_value_info(s_name, TensorProto.FLOAT, ["agents", self_dim]),
        helper.make_tensor_value_info(n_name, TensorProto.FLOAT, ["agents", k, NODE_DIM]),
        helper.make_tensor_value_info(e_name, TensorProto.FLOAT, ["agents", k, EDGE_DIM]),
        helper.make_tensor_value_info(m_name, mask_type, ["agents", k]),
    ]
    init = [
        numpy_helper.from_array(np.array([0], np.int64), "start0"),
        numpy_helper.from_array(np.array([output_dims], np.int64), "end0"),
        numpy_helper.from_array(np.array([3], np.int64), "start3"),
        numpy_helper.from_array(np.array([3 + output_dims], np.int64), "end3"),
        numpy_helper.from_array(np.array([1], np.int64), "axis1"),
        numpy_helper.from_array(np.array(scale, np.float32), "scale"),
        numpy_helper.from_array(np.array(0.0, np.float32), "zero"),
    ]
    nodes = [helper.make_node("Slice", [s_name, "start0", "end0", "axis1"], ["offset"]),
             helper.make_node("Mul", ["offset", "scale"], ["scaled"])]  # fmt: skip
    last = "scaled"
    if nan_on_negative_velocity:
        nodes += [helper.make_node("Slice", [s_name, "start3", "end3", "axis1"], ["velocity"]),
                  helper.make_node("Sqrt", ["velocity"], ["root"]), helper.make_node("Mul", ["root", "zero"], ["nan_or_zero"]),
                  helper.make_node("Add", ["scaled", "nan_or_zero"], ["with_nan"])]  # fmt: skip
        last = "with_nan"
    if reshape_to is not None:
        init.append(numpy_helper.from_array(np.array(reshape_to, np.int64), "fixed_shape"))
        nodes.append(helper.make_node("Reshape", [last, "fixed_shape"], ["reshaped"]))
        last = "reshaped"
    if output_type != TensorProto.FLOAT:
        nodes.append(helper.make_node("Cast", [last], ["cast"], to=output_type))
        last = "cast"
    nodes.append(helper.make_node("Identity", [last], [output_name]))
    dims = output_dims if declared_output_dims is None else declared_output_dims
    outputs = [helper.make_tensor_value_info(output_name, output_type, ["agents", dims])]
    graph = helper.make_graph(nodes, "linear_actor", inputs, outputs, init)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)], producer_name="swarmnav-tests")
    model.ir_version = 8
    props = {**METADATA, "k": str(k), **(metadata or {})}
    for key in drop_metadata:
        props.pop(key, None)
    for key, value in props.items():
        entry = model.metadata_props.add()
        entry.key, entry.value = key, str(value)
    path = Path(path)
    onnx.save(model, path)
    return path
