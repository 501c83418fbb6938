"""Prove that the exported ONNX actor flies like its torch checkpoint.

- open loop: the same observations through torch and onnxruntime, recorded from real
  rollouts of all three scenarios plus hand-made edge cases; max and mean |difference| of
  the acceleration output;
- closed loop: the same episodes flown in-process by each, success rates and the number
  of episodes whose outcome (per-UAV success and collision) differs.
"""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import torch

from swarmnav.runtime.actor import INPUT_NAMES, OnnxActor, OnnxPolicy
from swarmnav.runtime.graph import NeighbourGraph, build_neighbour_graph
from swarmnav.sim_hil.evaluate import evaluate
from swarmnav.sim_hil.metrics import outcome_signature
from swarmnav.sim_hil.scenario import generate_scenario, scenario_config
from swarmnav.sim_hil.world import BatchedWorld
from swarmnav.train.checkpoint import load_actor
from swarmnav.train.policy import TorchPolicy

SCENARIOS = ("easy", "medium", "hard")


def _concat(graphs: list[NeighbourGraph]) -> dict[str, np.ndarray]:
    parts = [g.as_inputs() for g in graphs]
    return {name: np.concatenate([p[name] for p in parts]) for name in INPUT_NAMES}


def recorded_observations(policy: TorchPolicy, per_scenario: int = 3400, seed: int = 2_000_000) -> dict[str, np.ndarray]:
    """Graphs met while the policy flies (with exploration noise, to cover more states)."""
    graphs = []
    rng = np.random.default_rng(seed)
    for i, scenario in enumerate(SCENARIOS):
        config = scenario_config(scenario)
        n_worlds = 16
        seeds = iter(range(seed + 10_000 * i, seed + 10_000 * (i + 1)))
        world = BatchedWorld(config, n_worlds, k=policy.k, seed_source=lambda _w, s=seeds: next(s))
        graph = world.reset([next(seeds) for _ in range(n_worlds)])
        collected = 0
        while collected < per_scenario:
            graphs.append(graph)
            collected += graph.mask.shape[0] * graph.mask.shape[1]
            u = np.clip(policy.act(graph) + rng.normal(0, 0.3, graph.self_features.shape[:-1] + (3,)), -1, 1)
            graph = world.step(u).graph
        world.close()
    return _concat(graphs)


def edge_case_observations(k: int) -> dict[str, np.ndarray]:
    """No neighbours; all K slots full; entities exactly at sensor range; an arrived UAV; the walls."""
    cfg = scenario_config("hard")
    arena = cfg.arena_size_m
    cases = []
    # no neighbours: one UAV alone in a large arena
    p = np.array([[50.0, 50.0, 50.0]])
    cases.append(build_neighbour_graph(p, np.zeros((1, 3)), p + 10, np.zeros((0, 3)), (100, 100, 100), k=k))
    # all K slots full: a UAV inside a dense cloud of obstacles
    rng = np.random.default_rng(0)
    p = np.array([[3.0, 3.0, 1.0], [3.5, 3.0, 1.0]])
    cloud = p[0] + rng.uniform(-1.4, 1.4, (60, 3)) * [1, 1, 0.6]
    cases.append(build_neighbour_graph(p, rng.normal(0, 1, (2, 3)), p[::-1], cloud, arena, k=k))
    # entities exactly at sensor range (2.0 m), UAV and obstacle
    p = np.array([[1.0, 3.0, 1.0], [3.0, 3.0, 1.0]])
    cases.append(build_neighbour_graph(p, np.zeros((2, 3)), p + [0, 1, 0], np.array([[1.0, 1.0, 1.0]]), (60, 60, 20), k=k))
    # an arrived UAV (on its target, hovering) and one flying fast
    s = generate_scenario(cfg, 5)
    v = np.zeros((5, 3))
    v[1] = [1.5, 0, 0]
    cases.append(build_neighbour_graph(s.targets.copy(), v, s.targets, s.obstacles, arena, k=k))
    # at the arena walls and corners
    p = np.array([[0.2, 0.2, 0.2], [5.8, 5.8, 1.8], [0.2, 3.0, 1.0], [3.0, 5.8, 0.2], [3.0, 3.0, 1.8]])
    cases.append(build_neighbour_graph(p, rng.normal(0, 1, (5, 3)), s.targets, s.obstacles, arena, k=k))
    return _concat(cases)


def open_loop_parity(policy_path: str | Path, onnx_path: str | Path, observations: int = 10_200) -> dict:
    torch_policy = TorchPolicy(policy_path)
    onnx_actor = OnnxActor(onnx_path, k=torch_policy.k)
    recorded = recorded_observations(torch_policy, per_scenario=observations // 3)
    edges = edge_case_observations(torch_policy.k)
    actor, meta = load_actor(policy_path)
    a_max = float(meta["world"]["a_max_mps2"])

    def compare(inputs: dict[str, np.ndarray]) -> np.ndarray:
        with torch.no_grad():
            mu = actor(*(torch.from_numpy(inputs[n]) for n in INPUT_NAMES))
        ours = (torch.tanh(mu) * a_max).numpy()
        theirs = onnx_actor.run(inputs)
        assert np.isfinite(theirs).all(), "onnxruntime produced non-finite accelerations"
        return np.abs(ours - theirs)

    diff_rec, diff_edge = compare(recorded), compare(edges)
    both = np.concatenate([diff_rec.reshape(-1), diff_edge.reshape(-1)])
    # The float32 noise floor: how far torch's own float32 result is from the same network in float64.
    actor64 = copy.deepcopy(actor).double()
    with torch.no_grad():
        inputs64 = [torch.from_numpy(recorded[n]) for n in INPUT_NAMES]
        inputs64 = [x if x.dtype == torch.bool else x.double() for x in inputs64]
        exact = torch.tanh(actor64(*inputs64)).numpy() * a_max
        single = (torch.tanh(actor(*(torch.from_numpy(recorded[n]) for n in INPUT_NAMES))) * a_max).numpy()
    return {
        "observations": int(recorded["mask"].shape[0] + edges["mask"].shape[0]),
        "recorded_observations": int(recorded["mask"].shape[0]),
        "edge_case_observations": int(edges["mask"].shape[0]),
        "max_abs_diff": float(both.max()),
        "mean_abs_diff": float(both.mean()),
        "edge_case_max_abs_diff": float(diff_edge.max()),
        "units": "m/s^2",
        "max_abs_diff_normalised_action": float(both.max() / a_max),
        "torch_float32_vs_float64_max_abs_diff": float(np.abs(single - exact).max()),
    }


def closed_loop_parity(policy_path: str | Path, onnx_path: str | Path, episodes: int = 200, seed: int = 1_000_000) -> dict:
    torch_policy, onnx_policy = TorchPolicy(policy_path), OnnxPolicy(onnx_path)
    report = {}
    for scenario in SCENARIOS:
        config = scenario_config(scenario)
        a = evaluate(torch_policy, config, episodes, seed, k=torch_policy.k)
        b = evaluate(onnx_policy, config, episodes, seed, k=onnx_policy.k)
        differing = sum(outcome_signature(x) != outcome_signature(y) for x, y in zip(a.episodes, b.episodes))
        report[scenario] = {
            "episodes": episodes,
            "seed": seed,
            "torch_success_rate": a.summary["success_rate"],
            "onnx_success_rate": b.summary["success_rate"],
            "torch_collision_rate": a.summary["collision_rate"],
            "onnx_collision_rate": b.summary["collision_rate"],
            "differing_episodes": int(differing),
        }
    return report


def parity_report(policy_path, onnx_path, episodes: int = 200, observations: int = 10_200) -> dict:
    open_loop = open_loop_parity(policy_path, onnx_path, observations)
    closed = closed_loop_parity(policy_path, onnx_path, episodes) if episodes > 0 else {}
    return {"policy": str(policy_path), "onnx": str(onnx_path), **open_loop, "closed_loop": closed}
