"""OMPL baselines (RRTConnect, PRM) on a wall with a gap, judged by validate_path."""
from __future__ import annotations

import numpy as np
import pytest
import torch

pytest.importorskip("ompl")

from ntrl_core.baselines.ompl_planners import OMPLPlanner
from ntrl_core.robot import PointRobot
from ntrl_core.scene.base import Scene
from ntrl_core.validate import path_length, validate_path


class Box:
    """Axis-aligned box obstacle (scene units), implementing the Obstacle protocol."""

    def __init__(self, lo, hi) -> None:
        self.lo = np.asarray(lo, dtype=np.float64)
        self.hi = np.asarray(hi, dtype=np.float64)
        self.dim = len(self.lo)

    def _sd(self, x, lib):
        c, h = 0.5 * (self.lo + self.hi), 0.5 * (self.hi - self.lo)
        if lib is torch:
            c, h = torch.as_tensor(c, dtype=x.dtype), torch.as_tensor(h, dtype=x.dtype)
            q = (x - c).abs() - h
            return q.clamp_min(0).norm(dim=-1) + q.amax(dim=-1).clamp_max(0)
        q = np.abs(x - c) - h
        return np.linalg.norm(np.maximum(q, 0), axis=-1) + np.minimum(q.max(axis=-1), 0)

    def distance(self, x: torch.Tensor) -> torch.Tensor:
        return self._sd(x, torch)

    def exact_distance(self, x: np.ndarray) -> np.ndarray:
        return self._sd(np.asarray(x, dtype=np.float64), np)

    def surface_samples(self, n: int, rng: np.random.Generator) -> np.ndarray:
        p = rng.uniform(self.lo, self.hi, size=(n, self.dim))
        k = rng.integers(self.dim, size=n)
        side = rng.integers(2, size=n)
        p[np.arange(n), k] = np.where(side == 1, self.hi[k], self.lo[k])
        return p

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return self.lo, self.hi


def wall_scene(dim: int = 2) -> Scene:
    """A wall at x = 0.5 with a gap 0.05 wide at y in [0.4, 0.45]."""
    lo, hi = np.zeros(dim), np.ones(dim)
    a_hi = np.array([0.55, 0.4] + [1.0] * (dim - 2))
    b_lo = np.array([0.45, 0.45] + [0.0] * (dim - 2))
    lower_wall = Box(np.array([0.45] + [0.0] * (dim - 1)), a_hi)
    upper_wall = Box(b_lo, np.array([0.55] + [1.0] * (dim - 1)))
    return Scene(dim, lo, hi, [lower_wall, upper_wall])


@pytest.fixture(scope="module")
def problem():
    scene = wall_scene()
    robot = PointRobot(scene)
    start = scene.to_unit(np.array([0.1, 0.9]))
    goal = scene.to_unit(np.array([0.9, 0.1]))
    return scene, robot, start, goal


@pytest.mark.parametrize("algo", ["rrtconnect", "prm"])
def test_solves_wall_with_gap(problem, algo: str) -> None:
    scene, robot, start, goal = problem
    r = OMPLPlanner(robot, algo).plan(start, goal, time_limit=10.0)
    assert r.success, r.error
    assert r.planner == algo
    assert validate_path(robot, r.path).valid
    np.testing.assert_array_equal(r.path[0], start)
    np.testing.assert_array_equal(r.path[-1], goal)
    assert r.length == pytest.approx(path_length(r.path))
    assert r.length <= r.info["raw_length"] + 1e-12
    # through the gap: the path must cross x = 0.5 (scene) between y = 0.4 and 0.45
    x = scene.from_unit(r.path)
    i = np.nonzero(np.diff(np.sign(x[:, 0] - 0.5)))[0][0]
    t = (0.5 - x[i, 0]) / (x[i + 1, 0] - x[i, 0])
    assert 0.4 < x[i, 1] + t * (x[i + 1, 1] - x[i, 1]) < 0.45


def test_unsimplified_is_longer(problem) -> None:
    _, robot, start, goal = problem
    raw = OMPLPlanner(robot, "rrtconnect", simplify=False).plan(start, goal, 10.0)
    assert raw.success, raw.error
    assert raw.length == pytest.approx(raw.info["raw_length"])
    simp = OMPLPlanner(robot, "rrtconnect").plan(start, goal, 10.0)
    assert simp.success and simp.length <= simp.info["raw_length"] + 1e-12


def test_prm_keeps_roadmap(problem) -> None:
    _, robot, start, goal = problem
    p = OMPLPlanner(robot, "prm")
    r1 = p.plan(start, goal, 10.0)
    r2 = p.plan(goal, start, 10.0)
    assert r1.success and r2.success
    assert r2.info["roadmap_vertices"] >= r1.info["roadmap_vertices"]


def test_discrete_resolution_mode(problem) -> None:
    _, robot, start, goal = problem
    r = OMPLPlanner(robot, "rrtconnect", resolution=0.01).plan(start, goal, 10.0)
    assert r.success, r.error
    assert validate_path(robot, r.path).valid


def test_a_path_that_clips_a_thin_wall_is_planned_again_exactly() -> None:
    # a wall 0.004 thick with a gap: motion samples 0.3 apart (and the 10x finer re-check,
    # 0.03 apart) step over it, so the sampled path crosses the wall and fails validation
    lo, hi = np.zeros(2), np.ones(2)
    scene = Scene(2, lo, hi, [Box([0.498, 0.0], [0.502, 0.8])])
    robot = PointRobot(scene)
    start, goal = scene.to_unit(np.array([0.2, 0.3])), scene.to_unit(np.array([0.8, 0.3]))
    r = OMPLPlanner(robot, "rrtconnect", resolution=0.3).plan(start, goal, 20.0)
    assert r.success, r.error
    assert r.info.get("replanned_exact") is True and r.info.get("resimplified") is True
    assert validate_path(robot, r.path).valid
    assert scene.from_unit(r.path)[:, 1].max() > 0.8  # round the wall's end, not through it


def test_3d_wall() -> None:
    scene = wall_scene(3)
    robot = PointRobot(scene)
    start, goal = scene.to_unit(np.array([0.1, 0.9, 0.5])), scene.to_unit(np.array([0.9, 0.1, 0.5]))
    r = OMPLPlanner(robot, "rrtconnect").plan(start, goal, 10.0)
    assert r.success, r.error
    assert validate_path(robot, r.path).valid


def test_invalid_inputs_are_errors(problem) -> None:
    scene, robot, start, goal = problem
    p = OMPLPlanner(robot, "rrtconnect")
    in_wall = scene.to_unit(np.array([0.5, 0.2]))
    cases = [
        (in_wall, goal, "collision"),
        (start, np.array([0.0, 0.7]), "out of bounds"),
        (start, np.zeros(3), "coordinates"),
        (np.array([np.nan, 0.0]), goal, "non-finite"),
        ("nonsense", goal, "not numeric"),
    ]
    for s, g, msg in cases:
        r = p.plan(s, g)
        assert not r.success and msg in r.error, (msg, r.error)


def test_unknown_and_missing_algorithms() -> None:
    robot = PointRobot(wall_scene())
    with pytest.raises(ValueError, match="LazyPRM"):
        OMPLPlanner(robot, "lazyprm")
    with pytest.raises(ValueError, match="unknown"):
        OMPLPlanner(robot, "nope")
