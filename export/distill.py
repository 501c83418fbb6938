"""DAgger distillation of a trained actor into a smaller student with the same graph contract.

Each round the student flies the world (all three scenarios; the teacher flies the first
round), the teacher labels every observation with its deterministic action tanh(mu), the
labelled observations join the dataset, and the student fits the whole dataset by MSE on
the action (as rsl_rl's distillation does). Rounds continue until ``steps`` env steps
have been flown.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from swarmnav.export.onnx_export import sha256_of
from swarmnav.runtime.actor import INPUT_NAMES
from swarmnav.runtime.errors import SwarmnavError
from swarmnav.sim_hil.scenario import EVALUATION_SEED_START, LEGACY_PLACEMENT, scenario_config
from swarmnav.sim_hil.world import BatchedWorld
from swarmnav.train.checkpoint import ACTOR_KIND, load_actor, save_atomic
from swarmnav.train.networks import GraphActor, actor_flops_per_agent, count_parameters

SCENARIOS = ("easy", "medium", "hard")


@dataclass
class DistillConfig:
    hidden_dim: int = 20  # 2 layers at 20 cost 23% of the 64-wide teacher's FLOPs (goal: <= 25%)
    gnn_layers: int = 2
    attention_heads: int = 1
    steps: int = 300_000  # env steps flown over all rounds
    rounds: int = 10  # better than 6 for the 20M teacher on validation episodes (docs/EXPORT.md)
    n_worlds: int = 16
    epochs_per_round: int = 4
    minibatch_size: int = 2048
    lr: float = 2e-3
    seed: int = 0
    placement: str | None = None  # the worlds' obstacle placement; None: the teacher's (its actor file's world)

    def __post_init__(self) -> None:
        if self.rounds < 1:
            raise SwarmnavError(f"distillation needs at least 1 round, got {self.rounds}")
        if self.steps < self.rounds * self.n_worlds * len(SCENARIOS):
            raise SwarmnavError(f"{self.steps:,} distillation steps cannot fill {self.rounds} rounds of "
                                f"{self.n_worlds} worlds x {len(SCENARIOS)} scenarios")  # fmt: skip


def _obs_tensors(inputs: dict[str, np.ndarray]) -> tuple[torch.Tensor, ...]:
    return tuple(torch.from_numpy(inputs[n]) for n in INPUT_NAMES)


def distill(teacher_path: str | Path, out_path: str | Path, config: DistillConfig | None = None, log=print) -> Path:
    cfg = config or DistillConfig()
    torch.manual_seed(cfg.seed)
    teacher, meta = load_actor(teacher_path)
    k = int(meta["k"])
    tied = meta["algo"] == "informappo"
    student = GraphActor(cfg.hidden_dim, cfg.gnn_layers, tied_edge=tied, heads=cfg.attention_heads)
    opt = torch.optim.Adam(student.parameters(), lr=cfg.lr)
    rng = np.random.default_rng(cfg.seed)
    data: dict[str, list[np.ndarray]] = {n: [] for n in (*INPUT_NAMES, "target")}
    steps_per_round = max(1, cfg.steps // cfg.rounds)
    placement = cfg.placement or (meta.get("world") or {}).get("obstacle_placement", LEGACY_PLACEMENT)
    worlds = {s: BatchedWorld(scenario_config(s, placement=placement), cfg.n_worlds, k=k,
                              seed_source=lambda _w: int(rng.integers(0, EVALUATION_SEED_START)))
              for s in SCENARIOS}  # fmt: skip
    graphs = {s: w.reset([int(rng.integers(0, EVALUATION_SEED_START)) for _ in range(cfg.n_worlds)])
              for s, w in worlds.items()}  # fmt: skip
    try:
        for round_ in range(cfg.rounds):
            pilot = teacher if round_ == 0 else student
            flown = 0
            while flown < steps_per_round:
                for scenario, world in worlds.items():
                    inputs = graphs[scenario].as_inputs()
                    with torch.no_grad():
                        label = torch.tanh(teacher(*_obs_tensors(inputs))).numpy()
                        act = label if pilot is teacher else torch.tanh(student(*_obs_tensors(inputs))).numpy()
                    for n in INPUT_NAMES:
                        data[n].append(inputs[n])
                    data["target"].append(label)
                    graphs[scenario] = world.step(act.reshape(cfg.n_worlds, -1, 3)).graph
                    flown += cfg.n_worlds
            dataset = {n: torch.from_numpy(np.concatenate(v)) for n, v in data.items()}
            size = dataset["target"].shape[0]
            loss_sum, batches = 0.0, 0
            for _ in range(cfg.epochs_per_round):
                perm = torch.randperm(size)
                for start in range(0, size, cfg.minibatch_size):
                    idx = perm[start : start + cfg.minibatch_size]
                    pred = torch.tanh(student(*(dataset[n][idx] for n in INPUT_NAMES)))
                    loss = torch.nn.functional.mse_loss(pred, dataset["target"][idx])
                    opt.zero_grad()
                    loss.backward()
                    opt.step()
                    loss_sum, batches = loss_sum + loss.item(), batches + 1
            log(f"round {round_ + 1}/{cfg.rounds}: {size:,} labelled observations, action MSE {loss_sum / batches:.5f}")
    finally:
        for w in worlds.values():
            w.close()

    payload = {
        **{key: value for key, value in meta.items() if key not in ("actor", "evaluation")},
        "kind": ACTOR_KIND,
        "hidden_dim": cfg.hidden_dim,
        "gnn_layers": cfg.gnn_layers,
        "attention_heads": cfg.attention_heads,
        "actor": {key: value.detach().clone() for key, value in student.state_dict().items()},
        "distilled_from": str(teacher_path),
        "teacher_sha256": sha256_of(teacher_path),
        "teacher_parameters": count_parameters(teacher),
        "teacher_flops_per_agent": actor_flops_per_agent(
            int(meta["hidden_dim"]), int(meta["gnn_layers"]), k, heads=int(meta.get("attention_heads", 1))
        ),
        "parameters": count_parameters(student),
        "flops_per_agent": actor_flops_per_agent(cfg.hidden_dim, cfg.gnn_layers, k, heads=cfg.attention_heads),
        "distill_env_steps": cfg.steps,
        "distill_rounds": cfg.rounds,
        "distill_placement": placement,
    }
    if "schema" not in payload:
        from swarmnav.runtime.graph import GRAPH_SCHEMA_VERSION

        payload["schema"] = GRAPH_SCHEMA_VERSION
    save_atomic(payload, out_path)
    return Path(out_path)
