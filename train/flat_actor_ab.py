"""Which part of RMAPPO keeps it from arriving: its actor, or the rest of its trainer? An A/B in EC-InforMAPPO's trainer.

    python -m swarmnav.train.flat_actor_ab --actor graph --out runs/flat_ab/graph         # the control
    python -m swarmnav.train.flat_actor_ab --actor flat --out runs/flat_ab/flat           # RMAPPO's actor
    python -m swarmnav.train.flat_actor_ab --actor flat-tanh --out runs/flat_ab/flat-tanh
    python -m swarmnav.train.flat_actor_ab --actor flat --hidden 256 --out runs/flat_ab/flat-256
    python -m swarmnav.train.flat_actor_ab --actor pooled --out runs/flat_ab/pooled

Every arm is MAPPOTrainer (train/mappo.py) exactly as `swarmnav train --algo ec-informappo --curriculum none` runs it:
its rollout, GAE, death masking, PPO update and its graph critic, the defaults of MAPPOConfig, seed 0. Only the actor
is replaced (``graph`` keeps EC-InforMAPPO's own, the control), by one of:

- ``flat``: RMAPPO's actor without the GRU (`--recurrence none`): the typed flat observation (train/recurrent.py),
  LayerNorm, two ReLU layers each followed by LayerNorm, a linear head;
- ``flat-tanh``: the same flat observation through the graph actor's own head MLP (two tanh layers, no LayerNorm);
- ``pooled``: no flattening: every slot of the graph (node and edge features) through one shared two-layer tanh MLP,
  a masked mean over the slots, then the graph actor's head on [that, self features]. The graph actor with its
  attention replaced by a mean: entities share weights, but none is weighed against another.

An arm is not resumable (it takes minutes). But for ``graph`` (whose files are `swarmnav train`'s), an arm's actor
file is arm.pt and its checkpoint.pt holds that actor only, under a kind of their own, which `swarmnav eval`, `export`
and `train --resume` refuse in one line. Each arm
writes its progress.csv (the training columns of every run): compare the arms' training success and collisions at the
same env steps (docs/BASELINES.md).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch
from torch import nn

from swarmnav.runtime.errors import SwarmnavError
from swarmnav.runtime.graph import DEFAULT_K, EDGE_DIM, GRAPH_SCHEMA_VERSION, NODE_DIM, SELF_DIM, NeighbourGraph
from swarmnav.sim_hil.evaluate import evaluate
from swarmnav.sim_hil.scenario import scenario_config
from swarmnav.train.checkpoint import load_actor, read_payload, save_atomic
from swarmnav.train.config import MAPPOConfig, curriculum_preset
from swarmnav.train.mappo import MAPPOTrainer, losses_function, policy_and_value_function
from swarmnav.train.networks import INIT_LOG_STD, LOG_STD_MAX, LOG_STD_MIN, _mlp
from swarmnav.train.policy import actor_mean, squashed_actions
from swarmnav.train.recurrent import ACTION_DIM, RecurrentCore, _linear, flat_observation, flat_observation_dim

ACTORS = ("graph", "flat", "flat-tanh", "pooled")
# The arms' actor and checkpoint files have a kind of their own: every other tool refuses them in one line.
DIAGNOSTIC_KIND = "swarmnav-flat-actor-ab"
VALIDATION_SEED = 1_500_000  # the gate's validation episodes: neither training nor Table 2's evaluation uses them


def typed_flat(self_features, node_features, edge_features, mask, n_agents: int) -> torch.Tensor:
    """The typed flat observation (train/recurrent.py:flat_observation) of a batch of graph inputs whose agents of one
    world are adjacent, (W * n_agents, 6 + 22 K)."""
    rows, k = mask.shape
    shape = (rows // n_agents, n_agents)
    arrays = (x.detach().cpu().numpy() for x in (self_features, node_features, edge_features, mask))
    graph = NeighbourGraph(*(a.reshape(shape + a.shape[1:]) for a in arrays))
    flat = flat_observation(graph, "typed").reshape(rows, -1)
    return torch.from_numpy(flat).to(self_features.device)


class DiagnosticActor(nn.Module):
    """GraphActor's interface (forward on the graph inputs -> the pre-tanh mean; std()) around another encoder."""

    def __init__(self, kind: str, k: int, n_agents: int, hidden_dim: int = 64) -> None:
        super().__init__()
        if kind not in ACTORS or kind == "graph":
            raise SwarmnavError(f"unknown diagnostic actor {kind!r}: one of {', '.join(ACTORS)}")
        self.kind, self.n_agents, self.hidden_dim = kind, n_agents, hidden_dim
        if kind == "flat":
            self.core = RecurrentCore(flat_observation_dim(k), hidden_dim, "none")
            self.head = _linear(hidden_dim, ACTION_DIM, 0.01)
        elif kind == "flat-tanh":
            self.head = _mlp([flat_observation_dim(k), hidden_dim, hidden_dim, ACTION_DIM], final_gain=0.01)
        else:
            self.slot = _mlp([NODE_DIM + EDGE_DIM, hidden_dim, hidden_dim], final_gain=float(np.sqrt(2)))
            self.head = _mlp([hidden_dim + SELF_DIM, hidden_dim, hidden_dim, ACTION_DIM], final_gain=0.01)
        self.log_std = nn.Parameter(torch.full((ACTION_DIM,), float(INIT_LOG_STD)))

    def forward(self, self_features, node_features, edge_features, mask) -> torch.Tensor:
        if self.kind == "pooled":
            weights = mask.float().unsqueeze(-1)
            h = torch.tanh(self.slot(torch.cat([node_features, edge_features], dim=-1))) * weights
            pooled = h.sum(dim=-2) / weights.sum(dim=-2).clamp(min=1.0)
            return self.head(torch.cat([pooled, self_features], dim=-1))
        x = typed_flat(self_features, node_features, edge_features, mask, self.n_agents)
        if self.kind == "flat-tanh":
            return self.head(x)
        features, _ = self.core.step(x, x.new_zeros(x.shape[0], self.hidden_dim), x.new_zeros(x.shape[0]))
        return self.head(features)

    def std(self) -> torch.Tensor:
        return self.log_std.clamp(LOG_STD_MIN, LOG_STD_MAX).exp()


class DiagnosticTrainer(MAPPOTrainer):
    """MAPPOTrainer with its actor replaced (its critic, rollout and update untouched)."""

    def __init__(self, *args, actor: str, hidden_dim: int, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.actor_kind = actor
        if actor == "graph":  # the control: EC-InforMAPPO's own actor, as `swarmnav train` builds it
            return
        cfg = self.config
        self.actor = DiagnosticActor(actor, cfg.k, self.world_config(0).n_uavs, hidden_dim).to(self.device)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=cfg.ppo.actor_lr, eps=1e-5)
        self._losses = losses_function(self.actor, self.critic, cfg)
        self._policy_and_value = policy_and_value_function(self.actor, self.critic, cfg)

    def _payload(self) -> dict:
        return {"kind": DIAGNOSTIC_KIND, "schema": GRAPH_SCHEMA_VERSION, "actor_kind": self.actor.kind,
                "hidden_dim": self.actor.hidden_dim, "env_steps": self.progress.env_steps, "seed": self.seed,
                "actor": self.actor.state_dict()}  # fmt: skip

    def save_actor(self, path: Path) -> Path:
        """graph's actor file as `swarmnav train` writes it; any other arm's as arm.pt (arm_stage0_easy.pt, ...): every
        actor.pt of the project is one `swarmnav eval` flies."""
        if self.actor_kind == "graph":
            return super().save_actor(path)
        path = path.with_name(path.name.replace("actor", "arm", 1))
        save_atomic(self._payload(), path)
        return path

    def save_checkpoint(self, path: Path | None = None) -> Path:
        """Not resumable (an arm is minutes): the actor as save_actor writes it, under the checkpoint's name."""
        if self.actor_kind == "graph":
            return super().save_checkpoint(path)
        path = path or self.out_dir / "checkpoint.pt"
        save_atomic(self._payload(), path)
        return path


class ApproachPolicy:
    """An actor's mean action a = tanh(mu) as an evaluation policy that also keeps every flight's nearest approach to
    its target (the norm of the self features' target offset, at every step the UAV observed)."""

    def __init__(self, actor: nn.Module, name: str) -> None:
        self.actor, self.name = actor, name
        self.nearest: list[float] = []
        self._nearest: np.ndarray | None = None

    def reset(self, worlds: list[int] | None) -> None:
        """Called by evaluate() for the worlds whose episode just ended (None before the first step)."""
        if worlds is None or self._nearest is None:
            self._nearest = None
            return
        for w in worlds:
            self.nearest.extend(float(d) for d in self._nearest[w])
            self._nearest[w] = np.inf

    def act(self, graph: NeighbourGraph) -> np.ndarray:
        d = np.sqrt((graph.self_features[..., :3] ** 2).sum(-1))  # (worlds, UAVs)
        self._nearest = d if self._nearest is None else np.minimum(self._nearest, d)
        with torch.no_grad():
            return squashed_actions(actor_mean(self.actor, graph), graph)


def fly(actor: nn.Module, scenario: str, episodes: int, seed: int = VALIDATION_SEED, *, k: int = DEFAULT_K,
        n_uavs: int | None = None) -> dict:  # fmt: skip
    """``episodes`` deterministic episodes from ``seed`` in the paper's world: success / collision / timeout % and, for
    the UAVs that never came within arrival distance, their nearest approach to the target (10th / 50th / 90th %)."""
    config = scenario_config(scenario, n_uavs)
    policy = ApproachPolicy(actor.eval(), f"flat_actor_ab:{scenario}")
    summary = evaluate(policy, config, episodes, seed, k=k).summary
    nearest = np.array(policy.nearest)
    if len(nearest) != episodes * config.n_uavs:
        raise AssertionError(f"{len(nearest)} flights recorded for {episodes} episodes of {config.n_uavs} UAVs")
    far = nearest[nearest > config.d_min_m]
    return {
        "scenario": scenario, "episodes": episodes, "seed": seed,
        # nested, so that `swarmnav table` never takes this diagnostic for an evaluation report
        "rates_percent": {key: summary[key] for key in ("success_rate", "collision_rate", "timeout_rate")},
        "flights": len(nearest),
        "not_arrived_nearest_m": np.percentile(far, [10, 50, 90]).round(2).tolist() if len(far) else None,
    }  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--actor", choices=ACTORS, required=True)
    parser.add_argument("--out", required=True)
    parser.add_argument("--steps", type=int, default=500_000)
    parser.add_argument("--scenario", default="easy")
    parser.add_argument("--hidden", type=int, default=64, help="the actor's hidden width")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--fly", type=int, default=200, metavar="EPISODES",
                        help="validation episodes (seeds from 1,500,000) flown by the trained actor, into fly.json")  # fmt: skip
    parser.add_argument("--fly-only", action="store_true", help="fly the arm already trained in --out, train nothing")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    config = MAPPOConfig()  # compile off, one process each for rollout and update: the actor is not GraphActor
    if args.fly_only:
        try:
            n_uavs = scenario_config(args.scenario).n_uavs
            actor, steps = load_arm(arm_file(Path(args.out), args.actor), args.actor, config.k, n_uavs)
        except SwarmnavError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        return write_fly(args, actor, steps)
    curriculum = curriculum_preset("none", args.scenario, args.steps)
    trainer = DiagnosticTrainer(config, curriculum, args.seed, args.out, actor=args.actor, hidden_dim=args.hidden)
    try:
        trainer.train(progress_bar=False)
    except SwarmnavError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    finally:
        trainer.close()
    return write_fly(args, trainer.actor, trainer.progress.env_steps) if args.fly else 0


def write_fly(args: argparse.Namespace, actor: nn.Module, env_steps: int) -> int:
    report = {"actor": args.actor, "hidden": args.hidden, "env_steps": env_steps, **fly(actor, args.scenario, args.fly)}
    (Path(args.out) / "fly.json").write_text(json.dumps(report, indent=2) + "\n")
    print(json.dumps(report))
    return 0


def arm_file(out: Path, kind: str) -> Path:
    """Where an arm trained into ``out`` left its final actor."""
    return out / ("actor.pt" if kind == "graph" else "arm.pt")


def load_arm(path: Path, kind: str, k: int, n_agents: int) -> tuple[nn.Module, int]:
    """An arm's trained actor and its env steps, from the file it wrote (arm_file)."""
    if kind == "graph":
        actor, meta = load_actor(path)
        return actor, int(meta.get("trained_env_steps", 0))
    payload = read_payload(path, (DIAGNOSTIC_KIND,), "not an actor file of swarmnav.train.flat_actor_ab")
    if payload["actor_kind"] != kind:
        raise SwarmnavError(f"{path}: holds a {payload['actor_kind']} arm, not {kind}")
    actor = DiagnosticActor(kind, k, n_agents, int(payload["hidden_dim"]))
    actor.load_state_dict(payload["actor"])
    return actor, int(payload["env_steps"])


if __name__ == "__main__":
    sys.exit(main())
