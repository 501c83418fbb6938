"""`swarmnav bench e2e`: setpoint latency through every process, and the CPU each one uses.

Simulated vehicles stream LOCAL_POSITION_NED over UDP in real time; one bridge per vehicle
and the runtime run as separate processes over real Zenoh; the runtime ticks as soon as every
vehicle has reported (telemetry trigger), so the figure is the pipeline, not a tick period.
Latency is measured at the vehicles: from sending LOCAL_POSITION_NED to receiving the
setpoint that echoes its time_boot_ms.
"""

from __future__ import annotations

from swarmnav.sim_hil.sil import DEFAULT_POLICY, SilHarness


def bench_e2e(policy: str | None = None, uavs: int = 5, rate_hz: float = 50.0, episodes: int = 2,
              obstacles: int | None = None) -> dict:  # fmt: skip
    harness = SilHarness(policy or DEFAULT_POLICY, "hard", episodes=episodes, seed=1_000_000, clock="realtime",
                         uavs=uavs, obstacles=obstacles, progress=False, trigger="telemetry",
                         position_rate_hz=rate_hz)  # fmt: skip
    report = harness.run()
    cpu = {name: 100.0 * s / report.wall_s for name, s in harness.cpu_s.items()}
    bridges = [v for k, v in cpu.items() if k.startswith("bridge")]
    runtimes = [v for k, v in cpu.items() if k.startswith("runtime")]
    return {
        "uavs": uavs,
        "position_rate_hz": rate_hz,
        "episodes": episodes,
        "wall_s": report.wall_s,
        "latency": report.latency,
        "cpu_pct_of_one_core": {
            "vehicles_process": cpu.get("vehicles", 0.0),
            "runtime": sum(runtimes),
            "bridge_mean": sum(bridges) / max(len(bridges), 1),
            "bridge_max": max(bridges, default=0.0),
            "bridges_total": sum(bridges),
        },
        "lockstep_timeouts": report.counters["vehicles"]["lockstep_timeouts"],
        "late_steps": report.counters["vehicles"]["late_steps"],
    }
