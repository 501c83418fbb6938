"""The paper's seven reward terms, one test each, and their weights."""

import numpy as np
import pytest

from swarmnav.sim_hil.scenario import WorldConfig
from swarmnav.sim_hil.world import REWARD_TERMS, reward_terms

CFG = WorldConfig()
TERM = {name: i for i, name in enumerate(REWARD_TERMS)}


def terms(d_prev=2.0, d=1.9, velocity=(1.0, 0, 0), to_target=(1.9, 0, 0), new_collisions=0, d_other=np.inf,
          first_arrival=False):  # fmt: skip
    return reward_terms(
        np.array([d_prev]), np.array([d]), np.array([velocity], float), np.array([to_target], float),
        np.array([new_collisions]), np.array([d_other]), np.array([first_arrival]), CFG,
    )[0]  # fmt: skip


def test_weights_are_the_papers():
    assert CFG.reward_weights == (1.0, 10.0, 0.5, 1.0, 1.0, 1.0, 2.5)
    assert REWARD_TERMS == ("arrival", "move", "orientation", "time", "hold", "collision", "safety")


def test_arrival_is_50_only_the_first_time():
    assert terms(d=0.05, first_arrival=True)[TERM["arrival"]] == 50.0
    assert terms(d=0.05, first_arrival=False)[TERM["arrival"]] == 0.0


def test_move_is_progress_while_away_and_zero_at_target():
    assert terms(d_prev=2.0, d=1.7)[TERM["move"]] == pytest.approx(0.3)
    assert terms(d_prev=1.7, d=2.0)[TERM["move"]] == pytest.approx(-0.3)
    assert terms(d_prev=0.3, d=0.08)[TERM["move"]] == 0.0


def test_orientation_is_the_cosine_and_zero_at_zero_speed():
    def cos(velocity):
        return terms(d=2.0, velocity=velocity, to_target=(2, 0, 0))[TERM["orientation"]]

    assert cos((1, 0, 0)) == pytest.approx(1.0)
    assert cos((0, 1, 0)) == pytest.approx(0.0, abs=1e-12)
    assert cos((-1, -1, 0)) == pytest.approx(-np.sqrt(0.5))
    assert cos((0, 0, 0)) == 0.0


def test_time_penalty_only_while_away():
    assert terms(d=1.0)[TERM["time"]] == -0.05
    assert terms(d=0.1)[TERM["time"]] == 0.0  # d <= d_min counts as arrived


def test_hold_only_at_target():
    assert terms(d=0.1)[TERM["hold"]] == 2.5
    assert terms(d=0.11)[TERM["hold"]] == 0.0


def test_collision_is_minus_100_per_event():
    assert terms(new_collisions=1)[TERM["collision"]] == -100.0
    assert terms(new_collisions=2)[TERM["collision"]] == -200.0
    assert terms(new_collisions=0)[TERM["collision"]] == 0.0


def test_safety_is_the_shortfall_below_d_safe():
    assert terms(d_other=0.1)[TERM["safety"]] == pytest.approx(-0.3)
    assert terms(d_other=0.4)[TERM["safety"]] == pytest.approx(0.0)
    assert terms(d_other=0.5)[TERM["safety"]] == 0.0
    assert terms(d_other=np.inf)[TERM["safety"]] == 0.0
