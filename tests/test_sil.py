"""Software-in-the-loop: separate processes over real MAVLink and Zenoh reproduce the in-process evaluation."""

import json
import os
import subprocess
import sys
import time

import numpy as np
import pytest
from conftest import make_fresh_actor

from swarmnav.runtime.actor import OnnxPolicy
from swarmnav.sim_hil.evaluate import evaluate
from swarmnav.sim_hil.metrics import EpisodeResult, outcome_signature
from swarmnav.sim_hil.scenario import scenario_config
from swarmnav.sim_hil.sil import DEFAULT_POLICY, SilHarness


@pytest.fixture(scope="module")
def fresh_onnx(tmp_path_factory):
    return make_fresh_actor(tmp_path_factory.mktemp("sil"), seed=3)[1]


def in_process(onnx, scenario, episodes, seed, uavs=None):
    return evaluate(OnnxPolicy(onnx), scenario_config(scenario, uavs=uavs), episodes, seed)


@pytest.mark.slow
@pytest.mark.parametrize("deployment, scenario, uavs", [("swarm", "hard", None), ("per-vehicle", "easy", 3)])
def test_lockstep_sil_reproduces_the_in_process_evaluation(fresh_onnx, tmp_path, deployment, scenario, uavs):
    """The runtime flies what evaluation flies."""
    # `swarmnav eval` has no geofence: turn the runtime's off to compare step by step (an untrained actor hits walls)
    harness = SilHarness(fresh_onnx, scenario, episodes=3, seed=1_000_000, clock="lockstep", deployment=deployment,
                         uavs=uavs, work_dir=tmp_path, progress=False, geofence=False)  # fmt: skip
    report = harness.run()
    reference = in_process(fresh_onnx, scenario, 3, 1_000_000, uavs)
    assert [e.seed for e in report.episodes] == [1_000_000, 1_000_001, 1_000_002]
    for sil, ref in zip(report.episodes, reference.episodes, strict=True):
        assert outcome_signature(sil) == outcome_signature(ref)
        assert sil.steps == ref.steps
        # MAVLink carries float32 state: ~1e-7 relative per step, summed over a few hundred rewards of up to
        # |100|, gives ~1e-5. Known issue (docs/FLIGHT.md): when a lockstep round takes longer than one
        # runtime tick (0.1 s; a loaded machine), the runtime ticks on a partial round and one step's
        # action differs slightly; seen once in four CI runs here as 7.6e-4 relative on one UAV's return,
        # outcomes and steps unchanged. rtol 2e-3 lets that pass; a wrong action policy-wide would not.
        # In the crash world a crashed UAV leaves every other graph: the vehicle reports it (disarmed, on the ground)
        # before its next state, and the runtime leaves it out, as the world does.
        np.testing.assert_allclose(sil.returns, ref.returns, rtol=2e-3, atol=1e-2)
    assert report.summary["success_rate"] == reference.summary["success_rate"]
    if scenario == "hard":  # some UAVs crash (the actor is untrained, the geofence off): crash parity is tested too
        assert any(ref.collisions.any() for ref in reference.episodes)
    assert report.latency["samples"] > 0 and report.latency["median_us"] > 0
    assert report.counters["vehicles"]["lockstep_timeouts"] == 0
    runtimes = [c for n, c in report.counters.items() if n.startswith("runtime")]
    # every runtime flew every step on fresh state with finite outputs, and took every episode's mission
    assert runtimes and all(c["setpoints"] > 0 and c["hold_stale_self"] == 0 and c["hold_bad_output"] == 0
                            and c.get("missions_rejected", 0) == 0 and c["missions_accepted"] >= 3 for c in runtimes)  # fmt: skip
    for name, counters in report.counters.items():
        if name.startswith("bridge"):
            assert counters["setpoints_sent"] > 0 and counters["mavlink_bad_data"] == 0


def test_sil_refuses_bad_models_before_starting_anything(tmp_path):
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"nope")
    from swarmnav.runtime.errors import SwarmnavError

    with pytest.raises(SwarmnavError, match="not a loadable ONNX"):
        SilHarness(bad, work_dir=tmp_path)


@pytest.mark.slow
@pytest.mark.skipif(not DEFAULT_POLICY.exists(), reason="no shipped policy yet")
def test_the_main_job_runs_with_no_arguments_but_the_episode_count(tmp_path):
    """`swarmnav sil` as the README runs it: the shipped student through the whole stack, the paper's metrics of
    the same episodes as `swarmnav eval` flies them (seed 1,000,000 on), the report and the plot written."""
    out = tmp_path / "sil.json"
    proc = subprocess.run([sys.executable, "-m", "swarmnav.cli", "sil", "--episodes", "2", "--quiet", "--json", str(out),
                           "--plot", str(tmp_path / "traj.png")], capture_output=True, text=True, timeout=300)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-2000:]
    data = json.loads(out.read_text())
    reference = in_process(DEFAULT_POLICY, "hard", 2, 1_000_000)
    assert data["interrupted"] is False and data["episodes"] == 2 and data["scenario"] == "hard"
    # the world it flew, as eval records it: `swarmnav table` marks and compares reports by it
    assert (data["collision_model"], data["boundary"], data["shield"]) == ("crash", "collision", "off")
    for key in ("success_rate", "collision_rate", "collision_frequency"):
        assert data[key] == reference.summary[key], key
    for sil, ref in zip(map(EpisodeResult.from_json, data["per_episode"]), reference.episodes, strict=True):
        assert sil.seed == ref.seed and outcome_signature(sil) == outcome_signature(ref)
        # The same outcome for every UAV; a tick on a partial round (counted) or float32 on the wire can move the last
        # arrival by a step, and the episode's returns then differ by that step's hold rewards (docs/FLIGHT.md).
        assert abs(sil.steps - ref.steps) <= 1
        if sil.steps == ref.steps:
            np.testing.assert_allclose(sil.returns, ref.returns, rtol=2e-3, atol=1e-2)
    assert data["setpoint_latency"]["samples"] > 0
    assert (tmp_path / "traj.png").read_bytes()[:4] == b"\x89PNG"


@pytest.mark.slow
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


class RealtimeRig:
    """Simulated vehicles (in this process) + one bridge per vehicle + one swarm runtime, as processes."""

    def __init__(self, onnx, tmp_path, uavs=3, seed=11, obstacles=None):
        from swarmnav.runtime.mission import write_mission
        from swarmnav.sim_hil.sil import _free_port, _free_udp_block
        from swarmnav.sim_hil.vehicles import SimulatedSwarm

        self.config = scenario_config("easy", uavs=uavs, obstacles=obstacles)
        self.zenoh_port = _free_port()
        vehicle_base, gcs_base = _free_udp_block(uavs), _free_udp_block(uavs)
        self.swarm = SimulatedSwarm(self.config, seed=seed, clock="realtime", vehicle_port_base=vehicle_base,
                                    gcs_port_base=gcs_base, swarm="rig")  # fmt: skip
        mission = tmp_path / "mission.json"
        m = self.swarm.mission()
        m["swarm"] = "rig"
        write_mission(m, mission)
        cli = [sys.executable, "-m", "swarmnav.cli"]
        self.procs = {"runtime": subprocess.Popen(cli + ["fly", "--onnx", str(onnx), "--mission", str(mission), "--swarm",
                                                         "--zenoh-port", str(self.zenoh_port)],
                                                  stdout=subprocess.PIPE, stderr=subprocess.DEVNULL)}  # fmt: skip
        self.wait_runtime_ready(60)
        self._bridge_cli = lambda i: (
            cli
            + [
                "bridge",
                "--vehicle",
                str(i),
                "--swarm",
                "rig",
                "--mavlink",
                f"udpin:127.0.0.1:{gcs_base + i - 1}",
                "--zenoh-port",
                str(self.zenoh_port),
            ]
        )
        for i in range(uavs):
            self.start_bridge(i + 1)
        self.swarm.start()

    def wait_runtime_ready(self, timeout_s: float) -> None:
        """Until the runtime prints its "flying ..." line: its policy, kernels and Zenoh session are up. As an operator
        would, the bridges start after it, so that they do not take the vehicles into OFFBOARD before it answers."""
        import select

        proc, printed, deadline = self.procs["runtime"], b"", time.monotonic() + timeout_s
        while b"flying " not in printed:
            left = deadline - time.monotonic()
            if left <= 0 or proc.poll() is not None:
                self.close()
                raise AssertionError(f"the runtime did not start within {timeout_s:g} s: {printed!r}")
            if select.select([proc.stdout], [], [], min(left, 0.5))[0]:
                printed += os.read(proc.stdout.fileno(), 4096)

    def start_bridge(self, vehicle: int) -> None:
        self.procs[f"bridge{vehicle}"] = subprocess.Popen(self._bridge_cli(vehicle), stdout=subprocess.DEVNULL,
                                                          stderr=subprocess.DEVNULL)  # fmt: skip

    def wait_all(self, mode, timeout_s, which=None):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            status = self.swarm.vehicle_status()
            if all(s.mode == mode for s in status if which is None or s.system_id in which):
                return time.monotonic()
            time.sleep(0.02)
        raise AssertionError(f"not all in {mode} after {timeout_s} s: {self.swarm.vehicle_status()}")

    def close(self):
        for p in self.procs.values():
            if p.poll() is None:
                p.terminate()
        for p in self.procs.values():
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
        self.swarm.close()


@pytest.mark.slow
@pytest.mark.skipif(not DEFAULT_POLICY.exists(), reason="no shipped policy yet")
def test_stopping_the_runtime_brings_every_vehicle_to_hold_within_1_s(tmp_path):
    """A crashed runtime: every vehicle in HOLD within 1.0 s, braked to a hover, no collision on the way.

    In an arena without obstacles: before HOLD a vehicle flies on its last setpoint for the bridge's
    0.3 s silence limit and then brakes at a_max, about a metre at full speed, so among obstacles a
    collision after the crash depends on where the crash caught it (it did, now and then, once the
    shipped policy flew fast). The walls and the other vehicles remain to be kept clear of."""
    rig = RealtimeRig(DEFAULT_POLICY, tmp_path, obstacles=0)
    try:
        rig.wait_all("OFFBOARD", 30)
        time.sleep(1.0)  # flying
        assert np.linalg.norm(rig.swarm.velocities(), axis=-1).max() > 0.2  # so braking to a hover means something
        before = rig.swarm.current_collisions()
        rig.procs["runtime"].kill()  # a crash, not a clean exit
        t_stop = time.monotonic()
        t_hold = rig.wait_all("HOLD", 5)
        assert t_hold - t_stop <= 1.0
        time.sleep(1.5)
        assert np.abs(rig.swarm.velocities()).max() < 0.05  # braked to a hover
        assert (rig.swarm.current_collisions() == before).all()
    finally:
        rig.close()


@pytest.mark.slow
@pytest.mark.skipif(not DEFAULT_POLICY.exists(), reason="no shipped policy yet")
def test_killing_one_bridge_does_not_stop_the_others(tmp_path):
    """Bridge 2 killed: its vehicle falls to HOLD (PX4's offboard loss), the others fly on. No obstacles, so that no
    vehicle crashes first (a crashed vehicle is disarmed and has no offboard loss to react to)."""
    rig = RealtimeRig(DEFAULT_POLICY, tmp_path, obstacles=0)
    try:
        rig.wait_all("OFFBOARD", 30)
        assert all(s.armed for s in rig.swarm.vehicle_status())
        rig.procs["bridge2"].kill()
        time.sleep(0.3)
        counts = [s.setpoints_received for s in rig.swarm.vehicle_stats()]
        rig.wait_all("HOLD", 3, which={2})  # its offboard stream is gone: PX4's offboard loss
        time.sleep(0.5)
        after = [s.setpoints_received for s in rig.swarm.vehicle_stats()]
        status = {s.system_id: s for s in rig.swarm.vehicle_status()}
        assert all(status[i].mode == "OFFBOARD" for i in (1, 3) if status[i].armed)
        assert after[0] > counts[0] + 10 or not status[1].armed
        assert after[2] > counts[2] + 10 or not status[3].armed
        assert after[1] == counts[1]
        # A bridge started again on a vehicle armed in the air takes it over (docs/BRIDGE.md): OFFBOARD again and
        # setpoints flowing (1.3-1.4 s after the restart here, the bridge's process start included).
        restarted = time.monotonic()
        rig.start_bridge(2)
        back = rig.wait_all("OFFBOARD", 20, which={2})
        assert back - restarted < 20
        time.sleep(0.5)
        assert rig.swarm.vehicle_stats()[1].setpoints_received > after[1] + 5
    finally:
        rig.close()


@pytest.mark.slow
def test_lockstep_sil_behind_the_shield_reproduces_eval_behind_the_shield(tmp_path):
    """`sil --shield cbf` (the runtime's shield, on MAVLink's float32 state) flies what `eval --shield cbf` (the same
    code on the world's state) flies: the same outcome for every UAV, with the shield stepping in on both. The
    shield switches between constraints discretely, so the float32 rounding of the wire can move one intervention
    by a step: an episode may then last a step longer or shorter, and its returns differ by about that step."""
    from swarmnav.sim_hil.evaluate import world_shield

    harness = SilHarness(DEFAULT_POLICY, "hard", episodes=2, seed=1_000_000, clock="lockstep", work_dir=tmp_path,
                         progress=False, shield="cbf")  # fmt: skip
    report = harness.run()
    config = scenario_config("hard")
    reference = evaluate(OnnxPolicy(DEFAULT_POLICY), config, 2, 1_000_000, shield=world_shield(config))
    for sil, ref in zip(report.episodes, reference.episodes, strict=True):
        assert outcome_signature(sil) == outcome_signature(ref) and abs(sil.steps - ref.steps) <= 2
        np.testing.assert_allclose(sil.returns, ref.returns, rtol=0.05, atol=2.5)
    # The runtime counts the shield's interventions per tick, and a loaded machine can split a round into more ticks
    # than world steps (35 and 54 against eval's 29 on two runs of these episodes): the count says the shield flew,
    # not how often per step.
    assert report.counters["runtime"]["shield"]["interventions"] > 0 < reference.summary["shield"]["interventions"]
