"""A trained baseline actor (RMAPPO, RMADDPG, RMATD3) as an evaluation policy: deterministic, with memory.

The GRU keeps one hidden state per world and agent. `evaluate` calls `reset(worlds)` for the
worlds whose episode just ended (their next step starts a new episode) and `reset()` before it
starts, so every episode starts from a zero state whatever the batch of worlds. Actions are
deterministic: tanh(mu) (or clip(mu, -1, 1)) for RMAPPO's Gaussian, the actor's output for the deterministic actors.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import torch

from swarmnav.runtime.errors import SwarmnavError
from swarmnav.runtime.graph import NeighbourGraph
from swarmnav.sim_hil.scenario import scenario_config
from swarmnav.train.config import BASELINE_ALGORITHMS
from swarmnav.train.recurrent import (
    DeterministicRecurrentActor,
    RecurrentGaussianActor,
    flat_observation,
    flat_observation_dim,
)
from swarmnav.train.runner import RECURRENT_TRAINING_KIND, checkpoint_algo, load_run_file


def is_recurrent_checkpoint(path: str | Path) -> bool:
    """True for an actor file or training checkpoint written by a baseline trainer."""
    return checkpoint_algo(path) in BASELINE_ALGORITHMS


def load_recurrent_actor(path: str | Path) -> tuple[torch.nn.Module, dict]:
    """The actor of a baseline actor file or training checkpoint, in eval mode, with its metadata."""
    payload = load_run_file(path)
    if payload["kind"] == RECURRENT_TRAINING_KIND:
        cfg = payload["config"]
        stages = payload["curriculum"]
        stage = min(payload["progress"]["stage"], len(stages) - 1)
        meta = {
            "algo": payload["algo"], "hidden_dim": cfg["hidden_dim"], "k": cfg["k"], "obs_dim": flat_observation_dim(cfg["k"]),
            "flat_layout": cfg.get("flat_layout", "nearest"),
            "action_squash": cfg.get("action_squash", "tanh"),
            "recurrence": cfg.get("recurrence", "gru"),
            "world": dataclasses.asdict(
                scenario_config(stages[stage][0], uavs=payload["n_uavs"], placement=payload.get("placement"))
            ),
            "trained_env_steps": payload["progress"]["env_steps"], "curriculum": payload["curriculum_name"],
            "seed": payload["seed"],
        }  # fmt: skip
    else:
        meta = {k: v for k, v in payload.items() if k != "actor"}
        meta.setdefault("flat_layout", "nearest")  # actor files before the typed layout
        meta.setdefault("action_squash", "tanh")  # and before the clip squash
        meta.setdefault("recurrence", "gru")  # and before the feed-forward option
    if meta["algo"] == "rmappo":
        actor = RecurrentGaussianActor(meta["obs_dim"], meta["hidden_dim"], meta["action_squash"], meta["recurrence"])
    elif meta["algo"] in ("rmaddpg", "rmatd3"):
        actor = DeterministicRecurrentActor(meta["obs_dim"], meta["hidden_dim"])
    else:
        raise SwarmnavError(f"{path}: unknown baseline algorithm {meta['algo']!r}")
    try:
        actor.load_state_dict(payload["actor"])
    except RuntimeError as exc:
        raise SwarmnavError(f"{path}: actor weights do not match its own description ({exc})") from None
    actor.eval()
    return actor, meta


class RecurrentPolicy:
    def __init__(self, path: str | Path, threads: int = 2) -> None:
        torch.set_num_threads(threads)
        self.actor, self.meta = load_recurrent_actor(path)
        self.name = str(path)
        self.k = int(self.meta["k"])
        self.hidden: torch.Tensor | None = None  # (worlds, agents, H)

    def reset(self, worlds: list[int] | None = None) -> None:
        """Forget the memory of these worlds (of all when None): their next step starts an episode."""
        if worlds is None or self.hidden is None:
            self.hidden = None
        else:
            self.hidden[list(worlds)] = 0.0

    def act(self, graph: NeighbourGraph) -> np.ndarray:
        lead = graph.self_features.shape[:-1]  # (worlds..., agents)
        obs = flat_observation(graph, self.meta["flat_layout"])
        obs = torch.from_numpy(obs.reshape(-1, lead[-1], flat_observation_dim(self.k)))
        worlds, agents = obs.shape[:2]
        if self.hidden is None or self.hidden.shape[:2] != (worlds, agents):
            self.hidden = torch.zeros(worlds, agents, self.actor.core.hidden_dim)
        with torch.no_grad():
            action, h = self.actor.deterministic_step(
                obs.reshape(worlds * agents, -1), self.hidden.reshape(worlds * agents, -1), torch.zeros(worlds * agents)
            )
        self.hidden = h.reshape(worlds, agents, -1)
        return action.numpy().astype(np.float64).reshape(lead + (3,))
