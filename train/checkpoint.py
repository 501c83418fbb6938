"""Checkpoint files: the actor file that evaluation and export read, and atomic writes.

An actor file is a dict saved with torch.save:
``{"kind": "swarmnav.actor", "schema": <graph schema>, "algo", "hidden_dim", "gnn_layers", "k",
"world": <WorldConfig fields>, "actor": <state_dict>, "trained_env_steps", "curriculum", "seed"}``.
A training checkpoint (``kind = swarmnav.training_checkpoint``) holds the actor too, so
evaluation and export accept either.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import torch

from swarmnav.runtime.errors import SwarmnavError
from swarmnav.runtime.graph import GRAPH_SCHEMA_VERSION
from swarmnav.sim_hil.scenario import WorldConfig
from swarmnav.train.config import STALL_MEMORY_GONE, MAPPOConfig
from swarmnav.train.networks import GraphActor
from swarmnav.train.options import flatten_saved

ACTOR_KIND = "swarmnav.actor"
TRAINING_KIND = "swarmnav.training_checkpoint"


def actor_payload(actor: GraphActor, config: MAPPOConfig, world: WorldConfig, **meta) -> dict:
    return {
        "kind": ACTOR_KIND,
        "schema": GRAPH_SCHEMA_VERSION,
        "algo": config.algo,
        "hidden_dim": config.hidden_dim,
        "gnn_layers": config.gnn_layers,
        "attention_heads": config.attention_heads,
        "k": config.k,
        "world": dataclasses.asdict(world),
        "actor": {k: v.detach().cpu() for k, v in actor.state_dict().items()},
        **meta,
    }


def save_atomic(payload: dict, path: str | Path) -> None:
    """Write to a temporary file and rename, so an interrupted save never leaves half a file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(payload, tmp)
    os.replace(tmp, path)


def read_payload(path: str | Path, kinds: tuple[str, ...], refusal: str) -> dict:
    """A torch file whose "kind" is one of ``kinds`` and whose schema is this build's; one line otherwise."""
    path = Path(path)
    if not path.is_file():
        raise SwarmnavError(f"{path}: no such checkpoint file")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:  # torch raises many types for a bad file
        raise SwarmnavError(f"{path}: not a readable torch checkpoint ({type(exc).__name__})") from None
    if not isinstance(payload, dict) or payload.get("kind") not in kinds:
        raise SwarmnavError(f"{path}: {refusal}")
    if payload.get("schema") != GRAPH_SCHEMA_VERSION:
        raise SwarmnavError(
            f"{path}: observation schema {payload.get('schema')!r} differs from this build's {GRAPH_SCHEMA_VERSION!r}"
        )
    refuse_stall_memory(path, payload)
    return payload


def refuse_stall_memory(path: str | Path, payload: dict) -> None:
    """Refuse, in one line, a file trained with the stall memory. It left the graph without a schema change (the
    layout without it is unchanged, docs/EXPORT.md), so a file says so in its world (actor files: stall_horizon_s)
    or its config (training checkpoints); 0 there, written while the option existed, meant off."""
    world = payload.get("world") if isinstance(payload.get("world"), dict) else {}
    stall = flatten_saved(payload.get("config") or {}).get("stall_horizon_s") or world.get("stall_horizon_s")
    if stall:
        raise SwarmnavError(f"{path}: {STALL_MEMORY_GONE.format(stall)}")


def load_checkpoint(path: str | Path, kind: str | None = None) -> dict:
    """Load a swarmnav checkpoint, failing with one clear line on anything else."""
    payload = read_payload(path, (ACTOR_KIND, TRAINING_KIND), "not a swarmnav actor checkpoint")
    if kind is not None and payload["kind"] != kind:
        raise SwarmnavError(f"{path}: is a {payload['kind']}, expected a {kind}")
    return payload


def load_actor(path: str | Path) -> tuple[GraphActor, dict]:
    """The actor of an actor file or training checkpoint, in eval mode, with its metadata."""
    payload = load_checkpoint(path)
    if payload["kind"] == TRAINING_KIND:
        cfg = MAPPOConfig.from_dict(payload["config"])
        stages = payload["curriculum"]
        stage = min(payload["progress"]["stage"], len(stages) - 1)
        from swarmnav.sim_hil.scenario import scenario_config

        meta = {
            "algo": cfg.algo, "hidden_dim": cfg.hidden_dim, "gnn_layers": cfg.gnn_layers, "k": cfg.k,
            "attention_heads": cfg.attention_heads,
            "world": dataclasses.asdict(
                scenario_config(stages[stage][0], uavs=payload["n_uavs"], placement=payload.get("placement"))
            ),
            "trained_env_steps": cfg.init_env_steps + payload["progress"]["env_steps"],
            "curriculum": payload["curriculum_name"],
            "seed": payload["seed"],
        }  # fmt: skip
        state = payload["actor"]
    else:
        meta = {k: v for k, v in payload.items() if k != "actor"}
        state = payload["actor"]
    actor = GraphActor(
        meta["hidden_dim"], meta["gnn_layers"], tied_edge=meta["algo"] == "informappo", heads=int(meta.get("attention_heads", 1)),
    )  # fmt: skip
    try:
        actor.load_state_dict(state)
    except RuntimeError as exc:
        raise SwarmnavError(f"{path}: actor weights do not match its own description ({exc})") from None
    actor.eval()
    return actor, meta


def actor_file_from_checkpoint(checkpoint: str | Path, out: str | Path) -> Path:
    """Write the actor of a training checkpoint (say, of a run still training) as an actor file.

    The actor file holds what `swarmnav eval`, `distill` and `export` read, including the checkpoint's
    env steps (`trained_env_steps`), so a snapshot of a long run is labelled with how far it had got."""
    load_checkpoint(checkpoint, kind=TRAINING_KIND)  # refuses anything but a training checkpoint
    actor, meta = load_actor(checkpoint)
    out = Path(out)
    save_atomic({"kind": ACTOR_KIND, "schema": GRAPH_SCHEMA_VERSION, **meta,
                 "actor": {k: v.detach().cpu() for k, v in actor.state_dict().items()}}, out)  # fmt: skip
    return out
