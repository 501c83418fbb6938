"""DAgger distillation of a trained actor into a smaller student with the same graph contract.

Each round the student flies the world (all three scenarios; the teacher flies the first
round), the teacher labels every observation with its deterministic action tanh(mu) (with
``shield="cbf"``: that action through the runtime's safety shield, the shielded teacher being
the expert), the labelled observations join the dataset, and the student fits the whole
dataset by MSE on the action (as rsl_rl's distillation does). Rounds continue until ``steps``
env steps have been flown. ``student_init="teacher"`` starts the student as a copy of the
teacher instead of fresh weights. The options are DistillConfig's (export/distill_config.py).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch

from swarmnav.export.distill_config import SCENARIOS, DistillConfig
from swarmnav.export.onnx_export import sha256_of
from swarmnav.runtime.actor import INPUT_NAMES
from swarmnav.runtime.errors import SwarmnavError
from swarmnav.runtime.shield import ShieldCounters
from swarmnav.sim_hil.evaluate import shield_actions, world_shield
from swarmnav.sim_hil.scenario import EVALUATION_SEED_START, LEGACY_PLACEMENT, scenario_config
from swarmnav.sim_hil.world import BatchedWorld
from swarmnav.train.checkpoint import ACTOR_KIND, load_actor, save_atomic
from swarmnav.train.networks import GraphActor, actor_flops_per_agent, count_parameters


def _obs_tensors(inputs: dict[str, np.ndarray]) -> tuple[torch.Tensor, ...]:
    return tuple(torch.from_numpy(inputs[n]) for n in INPUT_NAMES)


def distill(teacher_path: str | Path, out_path: str | Path, config: DistillConfig | None = None, log=print) -> Path:
    cfg = config or DistillConfig()
    torch.manual_seed(cfg.seed)
    teacher, meta = load_actor(teacher_path)
    k = int(meta["k"])
    tied = meta["algo"] == "informappo"
    student = GraphActor(cfg.hidden_dim, cfg.gnn_layers, tied_edge=tied, heads=cfg.attention_heads)
    if cfg.student_init == "teacher":
        shape = (int(meta["hidden_dim"]), int(meta["gnn_layers"]), int(meta.get("attention_heads", 1)))
        if shape != (cfg.hidden_dim, cfg.gnn_layers, cfg.attention_heads):
            raise SwarmnavError(f"--student-init teacher: the student must have the teacher's shape (--hidden-dim "
                                f"{shape[0]} --gnn-layers {shape[1]} --attention-heads {shape[2]})")  # fmt: skip
        student.load_state_dict(teacher.state_dict())
    opt = torch.optim.Adam(student.parameters(), lr=cfg.lr)
    rng = np.random.default_rng(cfg.seed)
    data: dict[str, list[np.ndarray]] = {n: [] for n in (*INPUT_NAMES, "target")}
    steps_per_round = max(1, cfg.steps // cfg.rounds)
    placement = cfg.placement or (meta.get("world") or {}).get("obstacle_placement", LEGACY_PLACEMENT)
    counts = dict.fromkeys(SCENARIOS, cfg.n_worlds)
    worlds = {s: BatchedWorld(scenario_config(s, placement=placement), counts[s], k=k,
                              seed_source=lambda _w: int(rng.integers(0, EVALUATION_SEED_START)))
              for s in SCENARIOS}  # fmt: skip
    graphs = {s: w.reset([int(rng.integers(0, EVALUATION_SEED_START)) for _ in range(counts[s])])
              for s, w in worlds.items()}  # fmt: skip
    shields = {s: world_shield(w.config) for s, w in worlds.items()} if cfg.shield == "cbf" else None
    interventions = ShieldCounters()

    def fit(epochs: int) -> tuple[int, float]:
        """``epochs`` passes over everything labelled so far; the dataset size and the mean minibatch MSE."""
        dataset = {n: torch.from_numpy(np.concatenate(v)) for n, v in data.items()}
        size = dataset["target"].shape[0]
        loss_sum, batches = 0.0, 0
        for _ in range(epochs):
            perm = torch.randperm(size)
            for start in range(0, size, cfg.minibatch_size):
                idx = perm[start : start + cfg.minibatch_size]
                pred = torch.tanh(student(*(dataset[n][idx] for n in INPUT_NAMES)))
                loss = torch.nn.functional.mse_loss(pred, dataset["target"][idx])
                opt.zero_grad()
                loss.backward()
                opt.step()
                loss_sum, batches = loss_sum + loss.item(), batches + 1
        return size, loss_sum / max(1, batches)

    try:
        for round_ in range(cfg.rounds):
            pilot = teacher if round_ == 0 else student
            flown, started = 0, time.perf_counter()
            while flown < steps_per_round:
                for scenario, world in worlds.items():
                    inputs = graphs[scenario].as_inputs()
                    with torch.no_grad():
                        label = torch.tanh(teacher(*_obs_tensors(inputs))).numpy()
                        if shields is not None:  # the shielded teacher is the expert: what it would fly here
                            per_world = label.reshape(counts[scenario], -1, 3)
                            label = shield_actions(shields[scenario], world, per_world, interventions)
                            label = label.reshape(-1, 3).astype(np.float32)
                        act = label if pilot is teacher else torch.tanh(student(*_obs_tensors(inputs))).numpy()
                    for n in INPUT_NAMES:
                        data[n].append(inputs[n])
                    data["target"].append(label)
                    graphs[scenario] = world.step(act.reshape(counts[scenario], -1, 3)).graph
                    flown += counts[scenario]
            flying = time.perf_counter() - started
            size, mse = fit(cfg.epochs_per_round)
            changed = f", the shield changed {interventions.interventions:,} labels" if shields else ""
            log(f"round {round_ + 1}/{cfg.rounds}: {size:,} labelled observations, action MSE {mse:.5f}{changed} "
                f"(flying {flying:.0f} s, fitting {time.perf_counter() - started - flying:.0f} s)")  # fmt: skip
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
        "distill_epochs": cfg.rounds * cfg.epochs_per_round,
        "distill_lr": [cfg.lr, cfg.lr],  # [first, last]: constant
        "distill_placement": placement,
        "distill_seed": cfg.seed,
        "distill_shield": cfg.shield,
        "distill_student_init": cfg.student_init,
    }
    if "schema" not in payload:
        from swarmnav.runtime.graph import GRAPH_SCHEMA_VERSION

        payload["schema"] = GRAPH_SCHEMA_VERSION
    save_atomic(payload, out_path)
    return Path(out_path)
