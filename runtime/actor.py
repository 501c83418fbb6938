"""The exported actor onboard: load an ONNX file, check its contract, run it.

numpy + onnxruntime only. A model is refused, with one line saying why, when its file is
not ONNX; when its metadata is missing, not a number, non-finite or non-positive; when its
observation schema or K differ from this runtime's graph builder; when its inputs and output
are not the graph contract (names, shapes, dtypes), checked by one dry-run inference on an
empty graph at load; and, given the vehicle's limits (runtime/limits.py), when the model was
trained for more than the vehicle may do: a larger per-axis acceleration or speed, or a step
longer than the vehicle's offboard-loss timeout. The metadata describes the model; the limits
decide what flies.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from swarmnav.runtime.errors import SwarmnavError
from swarmnav.runtime.graph import (
    DEFAULT_K,
    EDGE_DIM,
    GRAPH_SCHEMA_VERSION,
    NODE_DIM,
    SELF_FEATURES,
    NeighbourGraph,
)  # fmt: skip
from swarmnav.runtime.limits import VehicleLimits

INPUT_NAMES = ("self_features", "node_features", "edge_features", "mask")
INPUT_TYPES = {"self_features": "tensor(float)", "node_features": "tensor(float)", "edge_features": "tensor(float)",
               "mask": "tensor(bool)"}  # fmt: skip
OUTPUT_NAME = "acceleration"
OUTPUT_TYPE = "tensor(float)"
REQUIRED_METADATA = (
    "observation_schema", "k", "sensor_range_m", "a_max_mps2", "v_max_mps", "dt_s", "arena_size_m",
    "self_features", "node_features", "edge_features", "algorithm", "source_sha256", "evaluation",
)  # fmt: skip
_MAX_METADATA_NUMBER = 1e4  # no metadata quantity of a swarmnav actor (m, m/s, m/s^2, s) comes near it
_DRY_RUN_AGENTS = 2


def _positive_number(metadata: dict, name: str, where: str) -> float:
    """A metadata value that must be a finite positive number (a model's a_max, speed, step, range)."""
    text = metadata[name]
    try:
        value = float(text)
    except (TypeError, ValueError):
        raise SwarmnavError(f"{where}: metadata {name} = {text[:40]!r} is not a number") from None
    if not math.isfinite(value) or not 0.0 < value <= _MAX_METADATA_NUMBER:
        raise SwarmnavError(f"{where}: metadata {name} = {text[:40]!r} must be a finite number in (0, {_MAX_METADATA_NUMBER:g}]")
    return value


def _json_metadata(metadata: dict, name: str, where: str, kind: type):
    try:
        value = json.loads(metadata[name] or ("{}" if kind is dict else "null"))
    except (ValueError, RecursionError):
        raise SwarmnavError(f"{where}: metadata {name} is not valid JSON ({metadata[name][:40]!r})") from None
    if not isinstance(value, kind):
        raise SwarmnavError(f"{where}: metadata {name} must be a JSON {kind.__name__}, got {metadata[name][:40]!r}")
    return value


def check_model_within_limits(actor: OnnxActor, limits: VehicleLimits) -> None:
    """Refuse, in one line, a model trained for more than the vehicle may do (see the module docstring).

    The world's action is u * a_max on each axis, so a model's a_max_mps2 is a per-axis acceleration."""
    where = f"{actor.path}"
    source = "" if limits.source == "defaults" else f" (limits {limits.source})"
    for axis, limit in zip("xyz", limits.a_max_axis_mps2):
        if actor.a_max_mps2 > limit + 1e-9:
            raise SwarmnavError(f"{where}: the model commands up to {actor.a_max_mps2:g} m/s^2 per axis, the vehicle's "
                                f"{axis} limit is {limit:g}{source}")  # fmt: skip
    if actor.v_max_mps > limits.v_max_mps + 1e-9:
        raise SwarmnavError(f"{where}: the model was trained to fly at up to {actor.v_max_mps:g} m/s, the vehicle's "
                            f"limit is {limits.v_max_mps:g}{source}")  # fmt: skip
    if actor.dt_s > limits.offboard_loss_timeout_s:
        raise SwarmnavError(f"{where}: the model's step dt_s {actor.dt_s:g} s is longer than the vehicle's offboard-loss "
                            f"timeout {limits.offboard_loss_timeout_s:g} s{source}")  # fmt: skip


class OnnxActor:
    """An exported actor: graph in, acceleration setpoints (m/s^2, world axes) out."""

    def __init__(self, path: str | Path, *, k: int = DEFAULT_K, threads: int = 1, limits: VehicleLimits | None = None) -> None:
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
            raise SwarmnavError(f"{path}: observation schema {schema[:40]!r}, this runtime builds {GRAPH_SCHEMA_VERSION!r}")
        text_k = self.metadata["k"]
        if not (text_k.isdigit() and int(text_k) == k):
            raise SwarmnavError(f"{path}: model expects K={text_k[:20]} graph slots, this runtime builds K={k}")
        self.k = k
        self.a_max_mps2 = _positive_number(self.metadata, "a_max_mps2", str(path))
        self.v_max_mps = _positive_number(self.metadata, "v_max_mps", str(path))
        self.dt_s = _positive_number(self.metadata, "dt_s", str(path))
        self.sensor_range_m = _positive_number(self.metadata, "sensor_range_m", str(path))
        arena = _json_metadata(self.metadata, "arena_size_m", str(path), list)
        if len(arena) != 3 or not all(isinstance(x, (int, float)) and 0 < x < _MAX_METADATA_NUMBER for x in arena):
            raise SwarmnavError(f"{path}: metadata arena_size_m must be three positive numbers, got {arena!r}"[:200])
        self.arena_size_m = tuple(float(x) for x in arena)
        self.self_features = tuple(_json_metadata(self.metadata, "self_features", str(path), list))
        self.evaluation = _json_metadata(self.metadata, "evaluation", str(path), dict)
        if "stall" in self.self_features or "stall_horizon_s" in self.metadata:
            raise SwarmnavError(f"{path}: model observes the stall memory (a 7th self feature), which swarmnav no longer "
                                f"builds (docs/EXPORT.md): fly a model trained without it")  # fmt: skip
        if self.self_features != SELF_FEATURES:
            raise SwarmnavError(f"{path}: model's self features {list(self.self_features)} are not built by this runtime"[:200])
        self._check_contract()
        if limits is not None:
            check_model_within_limits(self, limits)

    def _check_contract(self) -> None:
        """The inputs and the output are the graph contract: names, shapes and dtypes declared, then one dry run."""
        path = self.path
        inputs = {i.name: i for i in self.session.get_inputs()}
        if set(inputs) != set(INPUT_NAMES):
            raise SwarmnavError(f"{path}: model inputs {sorted(inputs)} are not the graph contract {list(INPUT_NAMES)}")
        expected = {"self_features": [len(self.self_features)], "node_features": [self.k, NODE_DIM],
                    "edge_features": [self.k, EDGE_DIM], "mask": [self.k]}  # fmt: skip
        for name, tail in expected.items():
            shape, dtype = inputs[name].shape, inputs[name].type
            if len(shape) != len(tail) + 1 or list(shape[1:]) != tail:
                raise SwarmnavError(f"{path}: input {name} has shape {shape}, expected [agents, {', '.join(map(str, tail))}]")
            if dtype != INPUT_TYPES[name]:
                raise SwarmnavError(f"{path}: input {name} is {dtype}, expected {INPUT_TYPES[name]}")
        outputs = self.session.get_outputs()
        if [o.name for o in outputs] != [OUTPUT_NAME]:
            raise SwarmnavError(f"{path}: model outputs {[o.name for o in outputs]} are not the contract's [{OUTPUT_NAME!r}]")
        shape, dtype = outputs[0].shape, outputs[0].type
        if len(shape) != 2 or shape[1] != 3:
            raise SwarmnavError(f"{path}: output {OUTPUT_NAME} has shape {shape}, expected [agents, 3]")
        if dtype != OUTPUT_TYPE:
            raise SwarmnavError(f"{path}: output {OUTPUT_NAME} is {dtype}, expected {OUTPUT_TYPE}")
        # Declared shapes may be symbolic or wrong: one inference on an empty graph proves what comes out.
        a, k = _DRY_RUN_AGENTS, self.k
        dry = {"self_features": np.zeros((a, len(self.self_features)), np.float32),
               "node_features": np.zeros((a, k, NODE_DIM), np.float32),
               "edge_features": np.zeros((a, k, EDGE_DIM), np.float32), "mask": np.zeros((a, k), bool)}  # fmt: skip
        try:
            (out,) = self.session.run([OUTPUT_NAME], dry)
        except Exception as exc:  # onnxruntime's own exception types
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise SwarmnavError(f"{path}: the model fails a dry run on an empty graph ({first[:160]})") from None
        if not isinstance(out, np.ndarray) or out.shape != (a, 3) or out.dtype != np.float32:
            got = f"{getattr(out, 'dtype', type(out).__name__)} {getattr(out, 'shape', '')}"
            raise SwarmnavError(f"{path}: the model's dry run gave {got}, expected float32 ({a}, 3)")
        if not np.isfinite(out).all():
            raise SwarmnavError(f"{path}: the model's output on an empty graph is not finite")

    def accelerations(self, graph: NeighbourGraph) -> np.ndarray:
        """Accelerations (..., A, 3) for every agent of the graph, in one onnxruntime call."""
        x = graph.as_inputs()
        (out,) = self.session.run([OUTPUT_NAME], x)
        return out.reshape(graph.self_features.shape[:-1] + (3,))

    def run(self, inputs: dict[str, np.ndarray]) -> np.ndarray:
        (out,) = self.session.run([OUTPUT_NAME], inputs)
        return out

    def bound(self, graph: NeighbourGraph):
        """A call that runs the model on ``graph``'s own arrays as they are at each call, into one output array it
        returns every time: onnxruntime's I/O binding, with no input dict, no conversion and no output allocation per
        call (measured in `swarmnav bench runtime`). For a graph whose arrays are refilled in place (a reusing
        builder's); the call holds them, so they outlive it."""
        if graph.inputs is None or not all(a.flags.c_contiguous for a in graph.inputs.values()):
            raise ValueError("bound inference needs a graph refilled in place (a reusing builder's)")
        inputs = graph.inputs
        out = np.empty((len(inputs["self_features"]), 3), np.float32)
        binding = self.session.io_binding()
        for name, array in inputs.items():
            binding.bind_input(name, "cpu", 0, array.dtype, array.shape, array.ctypes.data)
        binding.bind_output(OUTPUT_NAME, "cpu", 0, np.float32, out.shape, out.ctypes.data)
        run = self.session.run_with_iobinding
        shape = graph.self_features.shape[:-1] + (3,)
        result = out.reshape(shape)
        held = (inputs, out)  # the bound memory lives as long as the call

        def infer() -> np.ndarray:
            run(binding)
            return result

        infer.held = held
        return infer


class OnnxPolicy:
    """An exported actor as an evaluation policy (the world takes u = acceleration / a_max)."""

    def __init__(self, path: str | Path) -> None:
        self.actor = OnnxActor(path)
        self.name = str(path)
        self.k = self.actor.k

    def act(self, graph: NeighbourGraph) -> np.ndarray:
        return self.actor.accelerations(graph).astype(np.float64) / self.actor.a_max_mps2
