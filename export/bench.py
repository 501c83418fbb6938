"""`swarmnav bench actor`: onnxruntime per-call latency (batch 1 and 5, one thread) beside torch eager."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from swarmnav.runtime.actor import INPUT_NAMES, OnnxActor
from swarmnav.runtime.benchmark import latency_stats_us
from swarmnav.runtime.graph import build_neighbour_graph
from swarmnav.sim_hil.scenario import generate_scenario, scenario_config


def _inputs(batch: int, k: int) -> dict[str, np.ndarray]:
    s = generate_scenario(scenario_config("hard", uavs=max(batch, 1)), 7)
    g = build_neighbour_graph(s.starts, np.zeros_like(s.starts), s.targets, s.obstacles, (6, 6, 2), k=k)
    return {n: v[:batch] for n, v in g.as_inputs().items()}


def _time_calls(fn, calls: int) -> list[float]:
    for _ in range(max(50, calls // 20)):
        fn()
    out = []
    for _ in range(calls):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def bench_actor(onnx_paths: list[str | Path], torch_paths: list[str | Path] | None = None, calls: int = 5000) -> dict:
    rows = []
    for path in onnx_paths:
        actor = OnnxActor(path, threads=1)
        for batch in (1, 5):
            x = _inputs(batch, actor.k)
            stats = latency_stats_us(_time_calls(lambda x=x, actor=actor: actor.run(x), calls))
            rows.append({"model": Path(path).name, "runtime": "onnxruntime", "batch": batch,
                         "parameters": int(actor.metadata.get("parameters", 0)), **stats})  # fmt: skip
    for path in torch_paths or []:
        import torch

        from swarmnav.train.checkpoint import load_actor

        torch.set_num_threads(1)
        actor, meta = load_actor(path)
        for batch in (1, 5):
            x = _inputs(batch, int(meta["k"]))
            tx = tuple(torch.from_numpy(x[n]) for n in INPUT_NAMES)

            def call(tx=tx, actor=actor):
                with torch.no_grad():
                    torch.tanh(actor(*tx))

            stats = latency_stats_us(_time_calls(call, calls))
            rows.append({"model": Path(path).name, "runtime": "torch eager", "batch": batch,
                         "parameters": sum(p.numel() for p in actor.parameters()), **stats})  # fmt: skip
    return {"intra_op_threads": 1, "rows": rows}
