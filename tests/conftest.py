"""Shared test helpers."""

from pathlib import Path

import torch

from swarmnav.export.onnx_export import export_onnx
from swarmnav.sim_hil.scenario import WorldConfig
from swarmnav.train.checkpoint import actor_payload, save_atomic
from swarmnav.train.config import MAPPOConfig
from swarmnav.train.networks import GraphActor
from swarmnav.train.options import build


def make_fresh_actor(folder: Path, seed: int = 0, output_scale: float = 0.3, evaluation: dict | None = None):
    """A freshly initialised actor checkpoint and its ONNX export. The output layer is widened
    (the default init is nearly zero), so the actor actually steers and parity is not trivially zero."""
    torch.manual_seed(seed)
    actor = GraphActor()
    with torch.no_grad():
        actor.head[-1].weight.normal_(0, output_scale)
    pt = Path(folder) / "fresh.pt"
    save_atomic(actor_payload(actor, build(MAPPOConfig), WorldConfig(), trained_env_steps=0), pt)
    return pt, export_onnx(pt, Path(folder) / "fresh.onnx", evaluation)
