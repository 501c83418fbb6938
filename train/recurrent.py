"""The baselines' observation and networks: the graph flattened to a vector, GRU actors and critics.

The flat observation of agent i is its self features followed by K slots, each slot an entity's node features,
edge features and mask bit (22 numbers), D = 6 + 22 K (534 for K = 24). Empty slots are zeros with mask 0, as in
the graph. No GNN: a slot's position is all the network knows of which entity it holds, so the layout decides
what a position means. Two layouts (``flat_layout``):

- ``typed`` (the default): slots grouped by entity type at fixed places, as MPE's flat observations are (the
  MAPPO reference's worlds: self, then landmarks, then the other agents):

      [self (6) | own target | the 6 walls (-x, +x, -y, +y, -z, +z) | U other UAVs, nearest first |
       K - 7 - U obstacles, nearest first]          U = min(N - 1, K - 7)

  An entity the graph does not hold (out of range, or beyond the graph's K nearest) leaves its slot empty.
- ``nearest``: the graph's own K slots in order, nearest first, whatever their type (the layout before ``typed``,
  kept to read the actors trained on it). Measured, it is why every baseline trained on it never arrived: the
  walls of a 2 m tall arena are about 1 m away, so the target, once nearer than them, jumps from a later slot to
  slot 0, and the trained RMAPPO actor stopped exactly there: in an empty arena its UAVs flew straight at their
  targets and held at 0.62-1.04 m, each within 0.1 m of its nearest wall's distance (docs/BASELINES.md).

A centralised input (the critics') is the concatenation of every agent's vector in the agent's
own frame of reference: row i is [x_i, x_(i+1), ..., x_(i-1)] (own first, the others in cyclic
order), so one shared critic gives each agent its own value from the whole world.

The recurrent base is MAPPO's (marlbenchmark/on-policy, use_recurrent_policy): LayerNorm on the
input, two ReLU layers each followed by LayerNorm, a GRU cell, LayerNorm. A step marked `first`
(an episode starts there) starts from a zero hidden state.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

from swarmnav.runtime.graph import EDGE_DIM, NODE_DIM, SELF_DIM, NeighbourGraph
from swarmnav.train.config import ACTION_SQUASHES, FLAT_LAYOUTS, RECURRENCES
from swarmnav.train.networks import LOG_STD_MAX, LOG_STD_MIN, gaussian_log_prob, squashed_gaussian_log_prob

SLOT_DIM = NODE_DIM + EDGE_DIM + 1
ACTION_DIM = 3


def flat_observation_dim(k: int) -> int:
    return SELF_DIM + k * SLOT_DIM


_TYPE_COLUMNS = slice(10, 14)  # the node features' one-hot entity type: uav, obstacle, target, wall
_UAV, _OBSTACLE, _TARGET, _WALL = range(4)
_FIXED_SLOTS = 7  # the target and the six walls


def flat_observation(graph: NeighbourGraph, layout: str = "typed") -> np.ndarray:
    """The graph as one vector per agent, (..., A, 6 + 22 K) float32 (the layouts in the module docstring; A, the
    graph's agents, is the N of the typed layout)."""
    mask = graph.mask[..., None].astype(np.float32)
    slots = np.concatenate([graph.node_features, graph.edge_features, mask], axis=-1)
    if layout == "typed":
        slots = _typed_slots(slots, graph.node_features, graph.mask)
    elif layout != "nearest":
        raise ValueError(f"unknown flat layout {layout!r}: one of {', '.join(FLAT_LAYOUTS)}")
    return np.concatenate([graph.self_features, slots.reshape(slots.shape[:-2] + (-1,))], axis=-1)


def _typed_slots(slots: np.ndarray, node: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """The graph's slots (..., A, K, 22), nearest first, moved to the typed layout's places."""
    k, agents = mask.shape[-1], mask.shape[-2]
    if k < _FIXED_SLOTS:
        raise ValueError(f"the typed flat layout needs K >= {_FIXED_SLOTS} (the target and six walls), got {k}")
    uav_slots = min(agents - 1, k - _FIXED_SLOTS)
    kind = np.where(mask, node[..., _TYPE_COLUMNS].argmax(-1), -1)
    # a wall's offset lies on its own axis only: the axis and its sign name the wall (-x, +x, -y, +y, -z, +z)
    axis = np.abs(node[..., :3]).argmax(-1)
    high = np.take_along_axis(node[..., :3], axis[..., None], -1)[..., 0] > 0
    uav, obstacle = kind == _UAV, kind == _OBSTACLE
    uav_rank, obstacle_rank = np.cumsum(uav, -1) - 1, np.cumsum(obstacle, -1) - 1  # in nearest-first order
    spare = k  # where what has no place goes (one slot past the end, dropped)
    place = np.full(mask.shape, spare)
    place = np.where(kind == _TARGET, 0, place)
    place = np.where(kind == _WALL, 1 + 2 * axis + high, place)
    place = np.where(uav & (uav_rank < uav_slots), _FIXED_SLOTS + uav_rank, place)
    obstacle_slots = k - _FIXED_SLOTS - uav_slots
    place = np.where(obstacle & (obstacle_rank < obstacle_slots), _FIXED_SLOTS + uav_slots + obstacle_rank, place)
    rows = math.prod(mask.shape) // k
    out = np.zeros((rows, k + 1, slots.shape[-1]), np.float32)
    out[np.arange(rows)[:, None], place.reshape(rows, k)] = slots.reshape(rows, k, -1)
    return out[:, :k].reshape(slots.shape)


def own_first_order(n_agents: int) -> torch.Tensor:
    """(N, N) indices: row i lists the agents i, i+1, ..., i-1."""
    return (torch.arange(n_agents)[:, None] + torch.arange(n_agents)[None, :]) % n_agents


def centralised(x: torch.Tensor) -> torch.Tensor:
    """Per-agent features (..., N, F) -> each agent's view of all of them, (..., N, N * F), own first."""
    return x[..., own_first_order(x.shape[-2]).to(x.device), :].flatten(-2)


def _linear(in_dim: int, out_dim: int, gain: float) -> nn.Linear:
    layer = nn.Linear(in_dim, out_dim)
    nn.init.orthogonal_(layer.weight, gain=gain)
    nn.init.zeros_(layer.bias)
    return layer


class RecurrentCore(nn.Module):
    """LayerNorm(input) -> 2 x (Linear, ReLU, LayerNorm) -> GRU cell -> LayerNorm; hidden (B, H).

    ``recurrence`` none leaves the GRU cell and its LayerNorm out (MAPPO's MLPBase): the features are the MLP's, and the
    hidden state passes through unchanged, so the trainers and policies that carry one need no second path."""

    def __init__(self, in_dim: int, hidden_dim: int = 64, recurrence: str = "gru"):
        super().__init__()
        if recurrence not in RECURRENCES:
            raise ValueError(f"unknown recurrence {recurrence!r}: one of {', '.join(RECURRENCES)}")
        self.hidden_dim = hidden_dim
        self.recurrence = recurrence
        relu = math.sqrt(2)
        self.input_norm = nn.LayerNorm(in_dim)
        self.mlp = nn.Sequential(
            _linear(in_dim, hidden_dim, relu), nn.ReLU(), nn.LayerNorm(hidden_dim),
            _linear(hidden_dim, hidden_dim, relu), nn.ReLU(), nn.LayerNorm(hidden_dim),
        )  # fmt: skip
        if recurrence == "none":
            return
        self.gru = nn.GRUCell(hidden_dim, hidden_dim)
        for name, param in self.gru.named_parameters():
            if "weight" in name:
                nn.init.orthogonal_(param)
            else:
                nn.init.zeros_(param)
        self.output_norm = nn.LayerNorm(hidden_dim)

    def step(self, x: torch.Tensor, h: torch.Tensor, first: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """One step: x (B, D), h (B, H), first (B,) 1.0 where an episode starts -> (features, new hidden)."""
        features = self.mlp(self.input_norm(x))
        if self.recurrence == "none":
            return features, h
        h = self.gru(features, h * (1.0 - first)[:, None])
        return self.output_norm(h), h

    def sequence(self, x: torch.Tensor, h: torch.Tensor, first: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """T steps: x (B, T, D), h (B, H) entering step 0, first (B, T) -> (features (B, T, H), hidden after T)."""
        features = self.mlp(self.input_norm(x))
        if self.recurrence == "none":
            return features, h
        out = []
        for t in range(x.shape[1]):
            h = self.gru(features[:, t], h * (1.0 - first[:, t])[:, None])
            out.append(h)
        return self.output_norm(torch.stack(out, dim=1)), h


class RecurrentGaussianActor(nn.Module):
    """RMAPPO's actor: u ~ N(mu, exp(log_std)), mu from the recurrent core (as GraphActor's head), and the action
    a = tanh(u) (``squash`` tanh) or clip(u, -1, 1) (clip); ``recurrence`` none drops the core's GRU."""

    def __init__(self, obs_dim: int, hidden_dim: int = 64, squash: str = "tanh", recurrence: str = "gru"):
        super().__init__()
        if squash not in ACTION_SQUASHES:
            raise ValueError(f"unknown action squash {squash!r}: one of {', '.join(ACTION_SQUASHES)}")
        self.squash = squash
        self.core = RecurrentCore(obs_dim, hidden_dim, recurrence)
        self.head = _linear(hidden_dim, ACTION_DIM, 0.01)
        self.log_std = nn.Parameter(torch.full((ACTION_DIM,), -0.5))

    def step(self, x, h, first):
        out, h = self.core.step(x, h, first)
        return self.head(out), h

    def sequence(self, x, h, first):
        out, h = self.core.sequence(x, h, first)
        return self.head(out), h

    def std(self) -> torch.Tensor:
        return self.log_std.clamp(LOG_STD_MIN, LOG_STD_MAX).exp()

    def action(self, u: torch.Tensor) -> torch.Tensor:
        """The action of a draw (or of the mean): tanh(u), or u clipped to [-1, 1]."""
        return torch.tanh(u) if self.squash == "tanh" else u.clamp(-1.0, 1.0)

    def log_prob(self, u: torch.Tensor, mu: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
        """log pi of the draw u: with tanh, of a = tanh(u) (the Jacobian included, as the graph actors); with clip,
        the Gaussian density of u itself, as the MAPPO reference (the environment's clip is not the policy's)."""
        if self.squash == "tanh":
            return squashed_gaussian_log_prob(u, mu, std)
        return gaussian_log_prob(u, mu, std).sum(-1)

    def deterministic_step(self, x, h, first):
        """The evaluation action: the mean, squashed: tanh(mu) or clip(mu, -1, 1)."""
        mu, h = self.step(x, h, first)
        return self.action(mu), h


class RecurrentValueCritic(nn.Module):
    """RMAPPO's value critic: V_i from the recurrent core over agent i's input (centralised, or its own observation)."""

    def __init__(self, in_dim: int, hidden_dim: int = 64, recurrence: str = "gru"):
        super().__init__()
        self.core = RecurrentCore(in_dim, hidden_dim, recurrence)
        self.head = _linear(hidden_dim, 1, 1.0)

    def step(self, x, h, first):
        out, h = self.core.step(x, h, first)
        return self.head(out).squeeze(-1), h

    def sequence(self, x, h, first):
        out, h = self.core.sequence(x, h, first)
        return self.head(out).squeeze(-1), h


class DeterministicRecurrentActor(nn.Module):
    """RMADDPG's and RMATD3's actor: a = tanh(head(core)) in [-1, 1]^3; exploration noise is added outside."""

    def __init__(self, obs_dim: int, hidden_dim: int = 64):
        super().__init__()
        self.core = RecurrentCore(obs_dim, hidden_dim)
        self.head = _linear(hidden_dim, ACTION_DIM, 0.01)

    def step(self, x, h, first):
        out, h = self.core.step(x, h, first)
        return torch.tanh(self.head(out)), h

    def sequence(self, x, h, first):
        out, h = self.core.sequence(x, h, first)
        return torch.tanh(self.head(out)), h

    def deterministic_step(self, x, h, first):
        return self.step(x, h, first)


class QCritic(nn.Module):
    """Q_i(all observations, all actions), both in agent i's own-first order: LayerNorm, 2 ReLU layers, linear.

    Feed-forward: together the agents' observations describe the world's state (positions,
    velocities, targets, nearby obstacles), so the centralised critic needs no memory; the
    recurrence is where partial observability is, in the decentralised actor.
    """

    def __init__(self, obs_dim: int, n_agents: int, hidden_dim: int = 64):
        super().__init__()
        relu = math.sqrt(2)
        self.obs_norm = nn.LayerNorm(n_agents * obs_dim)  # actions are already in [-1, 1]
        self.net = nn.Sequential(
            _linear(n_agents * (obs_dim + ACTION_DIM), hidden_dim, relu), nn.ReLU(),
            _linear(hidden_dim, hidden_dim, relu), nn.ReLU(),
            _linear(hidden_dim, 1, 1.0),
        )  # fmt: skip

    def forward(self, central_obs: torch.Tensor, central_actions: torch.Tensor) -> torch.Tensor:
        """(..., N * D) and (..., N * 3) -> Q (...)."""
        return self.net(torch.cat([self.obs_norm(central_obs), central_actions], dim=-1)).squeeze(-1)
