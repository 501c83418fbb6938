"""Shared test helpers."""

from pathlib import Path

import pytest
import torch

from swarmnav.export.onnx_export import export_onnx
from swarmnav.sim_hil.scenario import WorldConfig
from swarmnav.train.checkpoint import actor_payload, save_atomic
from swarmnav.train.config import MAPPOConfig
from swarmnav.train.networks import GraphActor
from swarmnav.train.options import build


def make_fresh_actor(
    folder: Path, seed: int = 0, output_scale: float = 0.3, evaluation: dict | None = None, stall_horizon_s: float = 0.0
):
    """A freshly initialised actor checkpoint and its ONNX export. The output layer is widened
    (the default init is nearly zero), so the actor actually steers and parity is not trivially zero.
    With ``stall_horizon_s`` the actor observes the stall memory, its weight on it made large enough to steer."""
    torch.manual_seed(seed)
    memory = stall_horizon_s > 0
    actor = GraphActor(self_dim=7 if memory else 6)
    with torch.no_grad():
        actor.head[-1].weight.normal_(0, output_scale)
        if memory:
            actor.encoder.embed.weight[:, 6].normal_(0, 3.0)
    name = "fresh-stall" if memory else "fresh"
    pt = Path(folder) / f"{name}.pt"
    world = WorldConfig(stall_horizon_s=stall_horizon_s)
    save_atomic(actor_payload(actor, build(MAPPOConfig, stall_horizon_s=stall_horizon_s), world, trained_env_steps=0), pt)
    return pt, export_onnx(pt, Path(folder) / f"{name}.onnx", evaluation)


@pytest.fixture(scope="session")
def stall_model(tmp_path_factory):
    """A fresh actor with the stall memory (horizon 1 s) and its ONNX export, shared by the tests that fly one."""
    return make_fresh_actor(tmp_path_factory.mktemp("stall"), seed=4, output_scale=0.5, stall_horizon_s=1.0)
