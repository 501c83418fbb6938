"""Software-in-the-loop: separate processes over real MAVLink and Zenoh reproduce the in-process evaluation."""

import json
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

from swarmnav.export.onnx_export import export_onnx
from swarmnav.runtime.actor import OnnxPolicy
from swarmnav.sim_hil.evaluate import evaluate
from swarmnav.sim_hil.metrics import outcome_signature
from swarmnav.sim_hil.scenario import WorldConfig, scenario_config
from swarmnav.sim_hil.sil import DEFAULT_POLICY, SilHarness
from swarmnav.train.checkpoint import actor_payload, save_atomic
from swarmnav.train.config import MAPPOConfig
from swarmnav.train.networks import GraphActor


@pytest.fixture(scope="module")
def fresh_onnx(tmp_path_factory):
    d = tmp_path_factory.mktemp("sil")
    torch.manual_seed(3)
    actor = GraphActor()
    with torch.no_grad():
        actor.head[-1].weight.normal_(0, 0.3)
    pt = d / "fresh.pt"
    save_atomic(actor_payload(actor, MAPPOConfig(), WorldConfig(), trained_env_steps=0), pt)
    return export_onnx(pt, d / "fresh.onnx")


def in_process(onnx, scenario, episodes, seed, uavs=None):
    return evaluate(OnnxPolicy(onnx), scenario_config(scenario, uavs=uavs), episodes, seed)


@pytest.mark.parametrize("deployment, scenario, uavs", [("swarm", "hard", None), ("per-vehicle", "easy", 3)])
def test_lockstep_sil_reproduces_the_in_process_evaluation(fresh_onnx, tmp_path, deployment, scenario, uavs):
    # `swarmnav eval` has no geofence: turn the runtime's off to compare step by step (an untrained actor hits walls)
    harness = SilHarness(fresh_onnx, scenario, episodes=3, seed=1_000_000, clock="lockstep", deployment=deployment,
                         uavs=uavs, work_dir=tmp_path, progress=False, geofence=False)  # fmt: skip
    report = harness.run()
    reference = in_process(fresh_onnx, scenario, 3, 1_000_000, uavs)
    assert [e.seed for e in report.episodes] == [1_000_000, 1_000_001, 1_000_002]
    for sil, ref in zip(report.episodes, reference.episodes, strict=True):
        assert outcome_signature(sil) == outcome_signature(ref)
        assert sil.steps == ref.steps
        np.testing.assert_allclose(sil.returns, ref.returns, atol=1e-2)
    assert report.summary["success_rate"] == reference.summary["success_rate"]
    assert report.latency["samples"] > 0 and report.latency["median_us"] > 0
    assert report.counters["vehicles"]["lockstep_timeouts"] == 0
    runtimes = [c for n, c in report.counters.items() if n.startswith("runtime")]
    assert runtimes and all(c["geofence"] == 0 and c["setpoints"] > 0 for c in runtimes)
    for name, counters in report.counters.items():
        if name.startswith("bridge"):
            assert counters["setpoints_sent"] > 0 and counters["mavlink_bad_data"] == 0


def test_sil_refuses_bad_models_before_starting_anything(tmp_path):
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"nope")
    from swarmnav.runtime.errors import SwarmnavError

    with pytest.raises(SwarmnavError, match="not a loadable ONNX"):
        SilHarness(bad, work_dir=tmp_path)


@pytest.mark.skipif(not DEFAULT_POLICY.exists(), reason="no shipped policy yet")
def test_the_main_job_runs_with_no_arguments_but_the_episode_count(tmp_path):
    out = tmp_path / "sil.json"
    proc = subprocess.run([sys.executable, "-m", "swarmnav.cli", "sil", "--episodes", "2", "--quiet", "--json", str(out),
                           "--plot", str(tmp_path / "traj.png")], capture_output=True, text=True, timeout=300)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-2000:]
    data = json.loads(out.read_text())
    for key in ("success_rate", "collision_rate", "collision_frequency", "average_return", "episodes", "scenario", "seed"):
        assert key in data
    assert data["episodes"] == 2 and data["setpoint_latency"]["samples"] > 0
    assert (tmp_path / "traj.png").read_bytes()[:4] == b"\x89PNG"


def test_a_dead_process_fails_the_run_cleanly(fresh_onnx, tmp_path):
    """Kill the runtime mid-run: the harness stops everything and reports which process died."""
    from swarmnav.runtime.errors import SwarmnavError

    harness = SilHarness(fresh_onnx, "easy", episodes=200, seed=5, clock="lockstep", work_dir=tmp_path, progress=False)
    import threading

    def kill_runtime_soon():
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            runtime = [c for c in harness.children if c.name == "runtime"]
            if runtime and (tmp_path / "bridge1.log").exists() and time.monotonic() > deadline - 52:
                runtime[0].proc.kill()
                return
            time.sleep(0.2)

    threading.Thread(target=kill_runtime_soon, daemon=True).start()
    with pytest.raises(SwarmnavError, match="runtime exited"):
        harness.run()
    assert all(c.proc.poll() is not None for c in harness.children)
