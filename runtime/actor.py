"""The exported actor onboard: load an ONNX file, check its contract, run it.

numpy + onnxruntime only. A model is refused, with one line saying why, when its file is
not ONNX, when its metadata is missing, or when its observation schema or K differ from
this runtime's graph builder.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from swarmnav.runtime.errors import SwarmnavError
from swarmnav.runtime.graph import (
    DEFAULT_K,
    EDGE_DIM,
    GRAPH_SCHEMA_VERSION,
    NODE_DIM,
    SELF_FEATURES,
    STALL_FEATURE,
    STALL_PROGRESS_M,
    NeighbourGraph,
)  # fmt: skip

INPUT_NAMES = ("self_features", "node_features", "edge_features", "mask")
OUTPUT_NAME = "acceleration"
REQUIRED_METADATA = (
    "observation_schema", "k", "sensor_range_m", "a_max_mps2", "dt_s", "arena_size_m",
    "self_features", "node_features", "edge_features", "algorithm", "source_sha256", "evaluation",
)  # fmt: skip


class OnnxActor:
    """An exported actor: graph in, acceleration setpoints (m/s^2, world axes) out."""

    def __init__(self, path: str | Path, *, k: int = DEFAULT_K, threads: int = 1) -> None:
        import onnxruntime as ort

        path = Path(path)
        if not path.is_file():
            raise SwarmnavError(f"{path}: no such model file")
        options = ort.SessionOptions()
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
        options.log_severity_level = 3
        try:
            self.session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime raises its own exception types for bad files
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise SwarmnavError(f"{path}: not a loadable ONNX model ({first[:160]})") from None
        self.path = path
        self.metadata = dict(self.session.get_modelmeta().custom_metadata_map)
        missing = [key for key in REQUIRED_METADATA if key not in self.metadata]
        if missing:
            raise SwarmnavError(f"{path}: not a swarmnav actor (metadata lacks {', '.join(missing)})")
        schema = self.metadata["observation_schema"]
        if schema != GRAPH_SCHEMA_VERSION:
            raise SwarmnavError(f"{path}: observation schema {schema!r}, this runtime builds {GRAPH_SCHEMA_VERSION!r}")
        self.k = int(self.metadata["k"])
        if self.k != k:
            raise SwarmnavError(f"{path}: model expects K={self.k} graph slots, this runtime builds K={k}")
        inputs = {i.name: i.shape for i in self.session.get_inputs()}
        if set(inputs) != set(INPUT_NAMES):
            raise SwarmnavError(f"{path}: model inputs {sorted(inputs)} are not the graph contract {list(INPUT_NAMES)}")
        self.self_features = tuple(json.loads(self.metadata["self_features"]))
        # The stall memory (runtime/graph.py stall_update): a model trained with it says how to keep it.
        self.stall_horizon_s, self.stall_arrived_m = 0.0, 0.0
        if self.self_features == SELF_FEATURES + (STALL_FEATURE,):
            try:
                self.stall_horizon_s = float(self.metadata["stall_horizon_s"])
                self.stall_arrived_m = float(self.metadata["stall_arrived_m"])
                progress_m = float(self.metadata["stall_progress_m"])
            except (KeyError, ValueError):
                raise SwarmnavError(f"{path}: model observes the stall memory but its metadata lacks how to keep it") from None
            if not self.stall_horizon_s > 0 or progress_m != STALL_PROGRESS_M:
                raise SwarmnavError(f"{path}: model's stall memory (horizon {self.stall_horizon_s} s, progress "
                                    f"{progress_m} m) is not one this runtime keeps ({STALL_PROGRESS_M} m)")  # fmt: skip
        elif self.self_features != SELF_FEATURES:
            raise SwarmnavError(f"{path}: model's self features {list(self.self_features)} are not built by this runtime")
        expected = {"self_features": [len(self.self_features)], "node_features": [self.k, NODE_DIM],
                    "edge_features": [self.k, EDGE_DIM], "mask": [self.k]}  # fmt: skip
        for name, tail in expected.items():
            if list(inputs[name][1:]) != tail:
                raise SwarmnavError(f"{path}: input {name} has shape {inputs[name]}, expected [agents, {tail}]")
        self.a_max_mps2 = float(self.metadata["a_max_mps2"])
        self.sensor_range_m = float(self.metadata["sensor_range_m"])
        self.dt_s = float(self.metadata["dt_s"])
        self.arena_size_m = tuple(json.loads(self.metadata["arena_size_m"]))
        self.evaluation = json.loads(self.metadata["evaluation"] or "{}")

    def accelerations(self, graph: NeighbourGraph) -> np.ndarray:
        """Accelerations (..., A, 3) for every agent of the graph, in one onnxruntime call."""
        x = graph.as_inputs()
        (out,) = self.session.run([OUTPUT_NAME], x)
        return out.reshape(graph.self_features.shape[:-1] + (3,))

    def run(self, inputs: dict[str, np.ndarray]) -> np.ndarray:
        (out,) = self.session.run([OUTPUT_NAME], inputs)
        return out


class OnnxPolicy:
    """An exported actor as an evaluation policy (the world takes u = acceleration / a_max)."""

    def __init__(self, path: str | Path) -> None:
        self.actor = OnnxActor(path)
        self.name = str(path)
        self.k = self.actor.k
        self.stall_horizon_s = self.actor.stall_horizon_s  # evaluation builds the graph the model needs

    def act(self, graph: NeighbourGraph) -> np.ndarray:
        return self.actor.accelerations(graph).astype(np.float64) / self.actor.a_max_mps2
