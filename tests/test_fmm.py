"""Fast-marching ground truth and the FMM planner, on tiny self-contained scenes."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from ntrl_core.baselines.fmm import (
    fmm_travel_time,
    grid_centres,
    grid_points,
    interpolate_grid,
)
from ntrl_core.planners.fmm_planner import FMMPlanner
from ntrl_core.robot import PointRobot
from ntrl_core.scene.base import Scene
from ntrl_core.speed import SpeedConfig, SpeedField
from ntrl_core.validate import validate_path


class Disc:
    """A disc / ball obstacle (scene units), implementing the Obstacle protocol."""

    def __init__(self, centre, radius: float) -> None:
        self.c = np.asarray(centre, dtype=np.float64)
        self.r = float(radius)
        self.dim = len(self.c)

    def distance(self, x: torch.Tensor) -> torch.Tensor:
        return (x - torch.as_tensor(self.c, dtype=x.dtype)).norm(dim=-1) - self.r

    def exact_distance(self, x: np.ndarray) -> np.ndarray:
        return np.linalg.norm(np.asarray(x, dtype=np.float64) - self.c, axis=-1) - self.r

    def surface_samples(self, n: int, rng: np.random.Generator) -> np.ndarray:
        v = rng.normal(size=(n, self.dim))
        return self.c + self.r * v / np.linalg.norm(v, axis=1, keepdims=True)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return self.c - self.r, self.c + self.r


def constant_speed(robot: PointRobot) -> SpeedField:
    # d_max far below any cell-centre clearance: S* = 1 on the whole grid
    return SpeedField(robot, SpeedConfig(d_min=1e-5, d_max=1e-4))


def test_grid_centres_convention() -> None:
    scene = Scene(2, [0.0, 0.0], [2.0, 1.0])  # unit bounds x: [-0.5, 0.5], y: [-0.25, 0.25]
    ax = grid_centres(scene, 4)
    assert len(ax) == 2
    np.testing.assert_allclose(ax[0], [-0.375, -0.125, 0.125, 0.375])
    np.testing.assert_allclose(ax[1], [-0.1875, -0.0625, 0.0625, 0.1875])
    # robots give the same grid as their scene
    for a, b in zip(grid_centres(PointRobot(scene), 4), ax):
        np.testing.assert_allclose(a, b)
    pts = grid_points(ax).reshape(4, 4, 2)
    assert pts[1, 2, 0] == ax[0][1] and pts[1, 2, 1] == ax[1][2]  # "ij": axis 0 = x


@pytest.mark.parametrize("dim,n,tol", [(2, 128, 0.01), (3, 40, 0.03)])
def test_free_space_matches_euclidean(dim: int, n: int, tol: float) -> None:
    scene = Scene(dim, -np.ones(dim), np.ones(dim))
    robot = PointRobot(scene)
    goal = np.full(dim, 0.0731)
    f = fmm_travel_time(robot, constant_speed(robot), goal, n)
    exact = np.linalg.norm(grid_points(f.axes) - goal, axis=1).reshape(f.T.shape)
    assert np.all(np.isfinite(f.T))
    assert np.abs(f.T - exact).max() < tol
    assert f.T.min() < f.spacing.max()  # T is measured from the goal point itself
    np.testing.assert_allclose(f.S, 1.0)


def test_non_square_bounds() -> None:
    scene = Scene(2, [0.0, 0.0], [2.0, 1.0])
    robot = PointRobot(scene)
    goal = np.array([0.2, -0.1])
    f = fmm_travel_time(robot, constant_speed(robot), goal, 96)
    assert not np.allclose(f.spacing[0], f.spacing[1])
    exact = np.linalg.norm(grid_points(f.axes) - goal, axis=1).reshape(f.T.shape)
    assert np.abs(f.T - exact).max() < 0.01


def test_obstacle_makes_time_longer_and_nan_inside() -> None:
    scene = Scene(2, [0.0, 0.0], [1.0, 1.0], [Disc([0.5, 0.5], 0.2)])
    robot = PointRobot(scene)
    goal = scene.to_unit(np.array([0.1, 0.5]))
    f = fmm_travel_time(robot, constant_speed(robot), goal, 96)
    pts = grid_points(f.axes)
    clear = robot.exact_clearance(pts).reshape(f.T.shape)
    assert np.all(np.isnan(f.T[clear <= 0])) and np.all(np.isnan(f.S[clear <= 0]))
    free = clear > 0
    assert np.all(np.isfinite(f.T[free]))
    straight = np.linalg.norm(pts - goal, axis=1).reshape(f.T.shape)
    assert np.all(f.T[free] >= straight[free] - 0.01)
    # behind the disc the detour is substantial
    behind = scene.to_unit(np.array([[0.9, 0.5]]))
    assert f.time_at(behind)[0] > np.linalg.norm(behind - goal) + 0.02


def test_slow_speed_near_obstacles_increases_time() -> None:
    scene = Scene(2, [0.0, 0.0], [1.0, 1.0], [Disc([0.5, 0.5], 0.1)])
    robot = PointRobot(scene)
    goal = scene.to_unit(np.array([0.2, 0.2]))
    fast = fmm_travel_time(robot, constant_speed(robot), goal, 64)
    slow = fmm_travel_time(robot, SpeedField(robot, SpeedConfig(d_min=0.01, d_max=0.1)), goal, 64)
    ok = np.isfinite(fast.T)
    assert np.all(slow.T[ok] >= fast.T[ok] - 1e-9)


def test_goal_in_collision_raises() -> None:
    scene = Scene(2, [0.0, 0.0], [1.0, 1.0], [Disc([0.5, 0.5], 0.2)])
    robot = PointRobot(scene)
    with pytest.raises(ValueError, match="collision"):
        fmm_travel_time(robot, constant_speed(robot), np.zeros(2), 32)


@pytest.mark.parametrize("dim", [2, 3])
def test_interpolation_exact_on_linear(dim: int) -> None:
    rng = np.random.default_rng(0)
    scene = Scene(dim, np.zeros(dim), np.arange(1, dim + 1, dtype=float))
    axes = grid_centres(scene, 9)
    a, b = rng.normal(size=dim), 0.3
    vals = (grid_points(axes) @ a + b).reshape((9,) * dim)
    lo = np.array([ax[0] for ax in axes])
    hi = np.array([ax[-1] for ax in axes])
    pts = rng.uniform(lo, hi, size=(200, dim))
    np.testing.assert_allclose(interpolate_grid(vals, axes, pts), pts @ a + b, atol=1e-12)
    # at the grid nodes it returns the node values; vector-valued grids interpolate per channel
    np.testing.assert_allclose(interpolate_grid(vals, axes, grid_points(axes)), vals.reshape(-1), atol=1e-12)
    vec = np.stack([vals, 2 * vals], axis=-1)
    np.testing.assert_allclose(interpolate_grid(vec, axes, pts)[:, 1], 2 * (pts @ a + b), atol=1e-12)


def test_fmm_planner_around_obstacle() -> None:
    scene = Scene(2, [0.0, 0.0], [1.0, 1.0], [Disc([0.5, 0.5], 0.2)])
    robot = PointRobot(scene)
    planner = FMMPlanner(robot, SpeedField(robot, SpeedConfig()), n=128)
    start = scene.to_unit(np.array([0.1, 0.5]))
    goal = scene.to_unit(np.array([0.9, 0.52]))
    r = planner.plan(start, goal)
    assert r.success, r.error
    assert r.planner == "fmm"
    assert validate_path(robot, r.path).valid
    np.testing.assert_allclose(r.path[0], start)
    np.testing.assert_allclose(r.path[-1], goal)
    assert r.length > np.linalg.norm(goal - start) + 0.05  # went around the disc
    assert not r.info["fmm_cached"] and r.planning_time_s >= r.info["fmm_time_s"] > 0
    # a second start to the same goal reuses the solved field
    results = planner.plan_batch(np.stack([start, scene.to_unit(np.array([0.5, 0.1]))]), np.stack([goal, goal]))
    assert all(x.success for x in results)
    assert all(x.info["fmm_cached"] for x in results)


def test_fmm_planner_invalid_inputs() -> None:
    scene = Scene(2, [0.0, 0.0], [1.0, 1.0], [Disc([0.5, 0.5], 0.2)])
    robot = PointRobot(scene)
    planner = FMMPlanner(robot, SpeedField(robot, SpeedConfig()), n=32)
    ok = scene.to_unit(np.array([0.1, 0.1]))
    for start, goal, msg in [
        (np.zeros(2), ok, "collision"),
        (ok, np.array([0.7, 0.0]), "out of bounds"),
        (ok, np.zeros(3), "coordinates"),
        (np.array([np.nan, 0.0]), ok, "non-finite"),
    ]:
        r = planner.plan(start, goal)
        assert not r.success and msg in r.error


def test_fmm_planner_unreachable() -> None:
    # a goal enclosed in a ring of discs is cut off from the start
    angles = np.linspace(0, 2 * np.pi, 24, endpoint=False)
    ring = [Disc([0.5 + 0.15 * np.cos(t), 0.5 + 0.15 * np.sin(t)], 0.05) for t in angles]
    scene = Scene(2, [0.0, 0.0], [1.0, 1.0], ring)
    robot = PointRobot(scene)
    planner = FMMPlanner(robot, SpeedField(robot, SpeedConfig()), n=64)
    r = planner.plan(scene.to_unit(np.array([0.1, 0.1])), np.zeros(2))
    assert not r.success and "unreachable" in r.error


def test_fmm_planner_symmetric_ridge() -> None:
    # start, disc and goal on one line: -grad T points straight at the disc along the ridge
    scene = Scene(2, [0.0, 0.0], [1.0, 1.0], [Disc([0.5, 0.5], 0.2)])
    robot = PointRobot(scene)
    planner = FMMPlanner(robot, SpeedField(robot, SpeedConfig()), n=128)
    r = planner.plan(scene.to_unit(np.array([0.9, 0.9])), scene.to_unit(np.array([0.1, 0.1])))
    assert r.success, r.error
    assert validate_path(robot, r.path).valid


def test_fmm_planner_start_next_to_obstacle() -> None:
    scene = Scene(2, [0.0, 0.0], [1.0, 1.0], [Disc([0.5, 0.5], 0.2)])
    robot = PointRobot(scene)
    planner = FMMPlanner(robot, SpeedField(robot, SpeedConfig()), n=64)
    start = scene.to_unit(np.array([0.5, 0.705]))  # 0.005 from the disc, under a cell (1/64)
    r = planner.plan(start, scene.to_unit(np.array([0.1, 0.1])))
    assert r.success, r.error


def test_fmm_through_obstacles_crosses_walls_at_the_slow_speed_and_stays_nan_inside() -> None:
    from ntrl_core.scene.boxes import Boxes

    # a wall across the whole scene: impassable for the planner's truth, slow for the PDE's
    wall = Boxes(np.array([[0.5, 0.5]]), np.array([[0.02, 1.2]]))
    scene = Scene(2, [0.0, 0.0], [1.0, 1.0], [wall])
    robot = PointRobot(scene)
    speed = SpeedField(robot, SpeedConfig(reshape_a=1.025), "maze")
    goal = scene.to_unit(np.array([0.3, 0.2]))
    masked = fmm_travel_time(robot, speed, goal, 100).T
    through = fmm_travel_time(robot, speed, goal, 100, through_obstacles=True).T
    behind = np.zeros_like(masked, dtype=bool)
    behind[60:] = True
    assert np.all(np.isinf(masked[behind]))
    assert np.all(np.isfinite(through[behind]))
    # crossing the 0.02 wall at S* = 0.012 costs at least its thickness / 0.012
    assert np.nanmin(through[behind]) > 0.02 / 0.012
    inside = ~(robot.exact_clearance(grid_points(grid_centres(robot, 100))) > 0).reshape(masked.shape)
    assert np.isnan(through[inside]).all() and np.isnan(masked[inside]).all()
    front = np.isfinite(masked)
    assert np.allclose(through[front], masked[front], rtol=0.02)


def test_a_finer_reference_resampled_at_the_coarse_cells_is_closer_to_the_truth() -> None:
    """evaluate._resample: fast marching on a 4x finer grid, read at the coarse cell centres, is
    nearer the exact distance than fast marching on the coarse grid; centres beside an obstacle
    take their free fine neighbours only (finite, no NaN leaking in)."""
    from ntrl_core.evaluate import _resample

    free = PointRobot(Scene(2, [0.0, 0.0], [1.0, 1.0]))
    goal = np.array([0.1, -0.2])
    exact = np.linalg.norm(grid_points(grid_centres(free, 32)) - goal, axis=1).reshape(32, 32)
    coarse = fmm_travel_time(free, constant_speed(free), goal, 32).T
    fine = _resample(fmm_travel_time(free, constant_speed(free), goal, 128).T, free, 128, 32)
    assert np.abs(fine - exact).mean() < 0.5 * np.abs(coarse - exact).mean()
    rob = PointRobot(Scene(2, [0.0, 0.0], [1.0, 1.0], obstacles=[Disc([0.5, 0.5], 0.2)]))
    sp = constant_speed(rob)
    c = fmm_travel_time(rob, sp, np.array([-0.4, -0.4]), 32).T
    f = _resample(fmm_travel_time(rob, sp, np.array([-0.4, -0.4]), 128).T, rob, 128, 32)
    ok = np.isfinite(c)
    assert np.isfinite(f[ok]).all()  # every free coarse cell has free fine neighbours
    assert np.isnan(f[np.isnan(c)]).mean() > 0.9  # deep inside the disc: no free neighbour
    np.testing.assert_allclose(f[ok], c[ok], rtol=0.05, atol=0.01)  # the same field, finer


@pytest.mark.parametrize("dim", [2, 3])
def test_spurious_minima_counts_the_valleys_of_a_field_but_not_its_goal(dim: int) -> None:
    """evaluate.spurious_minima: fast marching's field has none; each dip cut into it away from
    the goal is one region; a dip beside the goal, or inside an obstacle, is not counted."""
    from ntrl_core.evaluate import spurious_minima

    rob = PointRobot(Scene(dim, [0.0] * dim, [1.0] * dim, obstacles=[Disc([0.75] * dim, 0.15)]))
    n, goal = 24, np.full(dim, -0.3)
    t = fmm_travel_time(rob, constant_speed(rob), goal, n).T
    free = np.isfinite(t)
    assert spurious_minima(t, free, rob, goal) == 0
    pts = grid_points(grid_centres(rob, n)).reshape(*t.shape, dim)

    def dip(at, depth=1.0, width=0.05):
        return depth * np.exp(-np.sum((pts - np.asarray(at)) ** 2, axis=-1) / width**2)

    far = [np.r_[0.3, -0.3, [0.0] * (dim - 2)], np.r_[-0.3, 0.3, [0.0] * (dim - 2)]]
    valleys = t - dip(far[0]) - dip(far[1]) - dip(goal + 0.05)  # two far dips, one at the goal
    assert spurious_minima(valleys, free, rob, goal) == 2
    inside = np.where(free, t, -5.0)  # obstacle cells are left out, however low
    assert spurious_minima(inside, free, rob, goal) == 0


def test_fmm_error_solves_each_reference_once_with_a_cache(monkeypatch) -> None:
    """Training evaluates every few epochs against the same references: with ``refs`` each goal's
    fast marching (coarse, fine, both PDEs) is solved once, and the errors are unchanged."""
    import ntrl_core.evaluate as ev

    class Straight:
        def __call__(self, qs, qg, ctx=None):
            return 1.1 * (qs - qg).norm(dim=-1)

    rob = PointRobot(Scene(2, [0.0, 0.0], [1.0, 1.0], obstacles=[Disc([0.5, 0.5], 0.2)]))
    sp = constant_speed(rob)
    goals = np.array([[-0.4, -0.4], [0.35, 0.4]])
    calls = []
    real = ev.fmm_travel_time
    monkeypatch.setattr(ev, "fmm_travel_time", lambda *a, **k: calls.append(a[3]) or real(*a, **k))
    plain = ev.fmm_error(Straight(), rob, sp, goals, 24, ref_grid=48)
    assert len(calls) == 8  # 2 goals x 2 PDEs x (coarse + fine)
    refs: dict = {}
    first = ev.fmm_error(Straight(), rob, sp, goals, 24, ref_grid=48, refs=refs)
    again = ev.fmm_error(Straight(), rob, sp, goals, 24, ref_grid=48, refs=refs)
    assert len(calls) == 16 and first == plain == again
    assert plain["rel_error"] > 0.05  # the field is 10 % slow in the open: a real error was measured
    # the per-goal errors are those the mean is of, in the goals' order
    per = plain["rel_error_per_goal"]
    assert len(per) == 2 and np.isclose(np.mean(per), plain["rel_error"], atol=1e-6)
    alone = ev.fmm_error(Straight(), rob, sp, goals[1:], 24, ref_grid=48, refs=refs)
    assert np.isclose(per[1], alone["rel_error"], atol=1e-6) and not np.isclose(per[0], per[1])
