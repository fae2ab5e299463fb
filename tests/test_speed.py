"""The speed field S*: the clip, the demo's reshaping, the normal, and settings it refuses."""
from __future__ import annotations

import pytest
import torch

from ntrl_core.robot import PointRobot
from ntrl_core.scene.base import Scene
from ntrl_core.speed import SpeedConfig, SpeedField


def _robot() -> PointRobot:
    return PointRobot(Scene(2, [0.0, 0.0], [1.0, 1.0]))  # unit box; the bounds are walls


def test_clip_is_distance_over_d_max_between_the_margins():
    speed = SpeedField(_robot(), SpeedConfig(d_min=0.01, d_max=0.1))
    d = torch.tensor([-0.3, 0.0, 0.005, 0.01, 0.05, 0.1, 0.4], dtype=torch.float64)
    expected = torch.tensor([0.1, 0.1, 0.1, 0.1, 0.5, 1.0, 1.0], dtype=torch.float64)
    assert torch.allclose(speed.from_distance(d), expected)
    assert speed.s_min == pytest.approx(0.1)


def test_reshaping_follows_the_demo_formula_and_keeps_full_speed_at_one():
    a = 1.025
    speed = SpeedField(_robot(), SpeedConfig(d_min=0.0025, d_max=0.025, reshape_a=a))
    s = torch.tensor([0.1, 0.3, 0.7, 1.0], dtype=torch.float64)
    got = speed.from_distance(s * 0.025)
    assert torch.allclose(got, a * s**2 * (2 - s) ** 2 + 1 - a)
    assert float(got[-1]) == pytest.approx(1.0)
    assert speed.s_min == pytest.approx(0.0120025, rel=1e-6)  # the maze default's wall speed


def test_speed_and_normal_point_away_from_the_nearest_wall():
    robot = _robot()
    speed = SpeedField(robot, SpeedConfig(d_min=0.01, d_max=0.1))
    q = torch.tensor([[-0.45, 0.0], [0.0, 0.47]])  # 0.05 from the left wall, 0.03 from the top
    s, n = speed.speed_and_normal(q)
    assert torch.allclose(s, torch.tensor([0.5, 0.3]), atol=1e-6)
    assert torch.allclose(n, torch.tensor([[1.0, 0.0], [0.0, -1.0]]), atol=1e-6)


@pytest.mark.parametrize("cfg, match", [
    (SpeedConfig(d_min=0.05, d_max=0.05), "d_min < d_max"),
    (SpeedConfig(d_min=0.0, d_max=0.05), "d_min < d_max"),
    # a = 1.025 dips below zero under s ~ 0.08: the wall speed would be negative
    (SpeedConfig(d_min=0.002, d_max=0.025, reshape_a=1.025), "not positive"),
])
def test_settings_without_a_positive_speed_are_refused(cfg, match):
    with pytest.raises(ValueError, match=match):
        SpeedField(_robot(), cfg)
