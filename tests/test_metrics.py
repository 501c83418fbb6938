"""The Table 2 metrics, and the two that say how UAVs fail, against hand counts."""

import numpy as np
import pytest

from swarmnav.sim_hil.metrics import EpisodeResult, summarise


def episode(arrived, collisions, returns=None, steps=100):
    n = len(arrived)
    return EpisodeResult(seed=0, returns=np.array(returns or [0.0] * n), arrived=np.array(arrived),
                         collisions=np.array(collisions), steps=steps)  # fmt: skip


def test_every_uav_is_a_success_a_collision_or_a_timeout():
    # 8 UAVs: 3 successes, 2 arrived after colliding, 1 collided and never arrived, 2 timed out
    s = summarise([episode([True, True, False, True], [0, 2, 0, 0], [10.0, 4.0, -2.0, 8.0], steps=60),
                   episode([True, True, False, False], [0, 1, 1, 0], [6.0, 2.0, -6.0, -2.0])])  # fmt: skip
    assert s["success_rate"] == pytest.approx(100 * 3 / 8)
    assert s["collision_rate"] == pytest.approx(100 * 3 / 8)
    assert s["arrival_rate"] == pytest.approx(100 * 5 / 8)
    assert s["timeout_rate"] == pytest.approx(100 * 2 / 8)
    assert s["success_rate"] + s["collision_rate"] + s["timeout_rate"] == pytest.approx(100.0)
    assert s["collision_frequency"] == pytest.approx(4 / 8)
    assert s["average_return"] == pytest.approx(20.0 / 8)
    assert s["episodes"] == 2 and s["mean_episode_steps"] == 80.0
    with pytest.raises(ValueError, match="no episodes"):
        summarise([])


def test_collisions_by_kind_and_the_json_round_trip():
    kinds = np.array([[1, 0, 1], [0, 0, 0], [0, 1, 0]])  # obstacle, uav, wall per UAV
    e = EpisodeResult(seed=7, returns=np.array([1.0, 2.0, 3.0]), arrived=np.array([True, True, False]),
                      collisions=kinds.sum(-1), steps=42, collision_kinds=kinds)  # fmt: skip
    s = summarise([e])
    assert s["collision_frequency_by_kind"] == pytest.approx({"obstacle": 1 / 3, "uav": 1 / 3, "wall": 1 / 3})
    assert sum(s["collision_frequency_by_kind"].values()) == pytest.approx(s["collision_frequency"])
    back = EpisodeResult.from_json(e.to_json())
    assert back.to_json() == e.to_json() and back.collision_kinds.tolist() == kinds.tolist()
    # Episodes that did not record kinds (an older JSON) give no split rather than a wrong one.
    old = EpisodeResult.from_json({k: v for k, v in e.to_json().items() if k != "collision_kinds"})
    assert old.collision_kinds is None and "collision_frequency_by_kind" not in summarise([e, old])
