"""Export an actor checkpoint (teacher or student) to one self-contained ONNX file.

The graph computes the deterministic action in acceleration units,
``acceleration = tanh(mu(graph)) * a_max`` (m/s^2, world axes), from inputs named after
the observation contract with a dynamic batch (agents) dimension. There is no input
normaliser to fold in: the actor reads the graph features raw. Everything the runtime
must check travels in ``metadata_props`` (see ``runtime/actor.py``).
"""

from __future__ import annotations

import hashlib
import json
import logging
import warnings
from pathlib import Path

import torch
from torch import nn

from swarmnav import __version__
from swarmnav.runtime.actor import INPUT_NAMES, OUTPUT_NAME, REQUIRED_METADATA
from swarmnav.runtime.errors import SwarmnavError
from swarmnav.runtime.graph import (
    EDGE_DIM,
    EDGE_FEATURES,
    ENTITY_TYPES,
    GRAPH_SCHEMA_VERSION,
    NODE_DIM,
    NODE_FEATURES,
    SELF_DIM,
    SELF_FEATURES,
)
from swarmnav.train.checkpoint import load_actor
from swarmnav.train.networks import GraphActor, actor_flops_per_agent, count_parameters

OPSET = 18


class DeterministicAcceleration(nn.Module):
    """tanh(mu) scaled to acceleration units: what flies."""

    def __init__(self, actor: GraphActor, a_max_mps2: float) -> None:
        super().__init__()
        self.actor = actor
        self.a_max_mps2 = float(a_max_mps2)

    def forward(self, self_features, node_features, edge_features, mask):
        return torch.tanh(self.actor(self_features, node_features, edge_features, mask)) * self.a_max_mps2


def sha256_of(path: str | Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def export_onnx(policy_path: str | Path, out_path: str | Path, evaluation: dict | None = None) -> Path:
    """Write the ONNX actor of a checkpoint; returns the output path."""
    import onnx

    actor, meta = load_actor(policy_path)
    world = meta["world"]
    k = int(meta["k"])
    model = DeterministicAcceleration(actor, world["a_max_mps2"]).eval()
    example = (
        torch.zeros(2, SELF_DIM),
        torch.zeros(2, k, NODE_DIM),
        torch.zeros(2, k, EDGE_DIM),
        torch.ones(2, k, dtype=torch.bool),
    )
    agents = torch.export.Dim("agents")
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    logging.getLogger("torch.onnx").setLevel(logging.ERROR)  # "torchvision is not installed" notices
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        program = torch.onnx.export(
            model, example, input_names=list(INPUT_NAMES), output_names=[OUTPUT_NAME],
            dynamic_shapes={name: {0: agents} for name in INPUT_NAMES}, opset_version=OPSET, dynamo=True,
            verbose=False,
        )  # fmt: skip
    proto = program.model_proto
    hidden, layers, heads = int(meta["hidden_dim"]), int(meta["gnn_layers"]), int(meta.get("attention_heads", 1))
    props = {
        "swarmnav_version": __version__,
        "observation_schema": GRAPH_SCHEMA_VERSION,
        "k": str(k),
        "sensor_range_m": str(world["sensor_range_m"]),
        "a_max_mps2": str(world["a_max_mps2"]),
        "v_max_mps": str(world["v_max_mps"]),
        "dt_s": str(world["dt_s"]),
        "arena_size_m": json.dumps(list(world["arena_size_m"])),
        "uav_radius_m": str(world["uav_radius_m"]),
        "obstacle_radius_m": str(world["obstacle_radius_m"]),
        "self_features": json.dumps(list(SELF_FEATURES)),
        "node_features": json.dumps(list(NODE_FEATURES)),
        "edge_features": json.dumps(list(EDGE_FEATURES)),
        "entity_types": json.dumps(list(ENTITY_TYPES)),
        "output": "acceleration_mps2 (world axes x, y, z up) = tanh(mu) * a_max",
        "algorithm": str(meta["algo"]),
        "hidden_dim": str(hidden),
        "gnn_layers": str(layers),
        "attention_heads": str(heads),
        "parameters": str(count_parameters(actor)),
        "flops_per_agent": str(actor_flops_per_agent(hidden, layers, k, heads=heads)),
        "trained_env_steps": str(meta.get("trained_env_steps", "")),
        "curriculum": str(meta.get("curriculum", "")),
        "distilled_from_sha256": str(meta.get("teacher_sha256", "")),
        "source_checkpoint": Path(policy_path).name,
        "source_sha256": sha256_of(policy_path),
        "evaluation": json.dumps(evaluation or meta.get("evaluation") or {}),
    }
    missing = set(REQUIRED_METADATA) - props.keys()
    assert not missing, missing
    for node in proto.graph.node:  # the exporter's per-node source traces: half the file, no use onboard
        del node.metadata_props[:]
        node.doc_string = ""
    del proto.metadata_props[:]
    for key, value in props.items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = key, value
    proto.producer_name = "swarmnav"
    proto.producer_version = __version__
    onnx.checker.check_model(proto, full_check=True)
    onnx.save(proto, out_path)
    return out_path


def require_actor_checkpoint(path: str | Path) -> None:
    if Path(path).suffix == ".onnx":
        raise SwarmnavError(f"{path}: is an ONNX file; export takes an actor checkpoint (.pt)")
