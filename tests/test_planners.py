"""Planners over a cost-to-go: free space, a disc obstacle with its exact geodesic, fallback,
input errors and shortcutting. Obstacles and the obstacle-aware cost live here (no model)."""
from __future__ import annotations

import time

import numpy as np
import pytest
import torch
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from ntrl_core.planners import (
    EuclideanCostToGo,
    FallbackPlanner,
    GradientConfig,
    GradientPlanner,
    MarchConfig,
    MPPIConfig,
    MPPIPlanner,
    PlanResult,
    ShortcutConfig,
    TGuidedRRT,
    TGuidedRRTConfig,
    segments_clear,
    shortcut_path,
)
from ntrl_core.planners.march import segments_certified_np
from ntrl_core.robot import PointRobot
from ntrl_core.scene.base import Scene
from ntrl_core.validate import path_length, validate_path


class Disc:
    """Disc obstacle (scene units)."""

    dim = 2

    def __init__(self, center, radius: float) -> None:
        self.c = np.asarray(center, dtype=np.float64)
        self.r = float(radius)

    def distance(self, x: torch.Tensor) -> torch.Tensor:
        return (x - torch.as_tensor(self.c, dtype=x.dtype)).norm(dim=-1) - self.r

    def exact_distance(self, x: np.ndarray) -> np.ndarray:
        return np.linalg.norm(np.asarray(x, dtype=np.float64) - self.c, axis=-1) - self.r

    def surface_samples(self, n: int, rng: np.random.Generator) -> np.ndarray:
        a = rng.uniform(0, 2 * np.pi, n)
        return self.c + self.r * np.stack([np.cos(a), np.sin(a)], 1)

    def bounds(self):
        return self.c - self.r, self.c + self.r


class Box:
    """Axis-aligned box obstacle (scene units), exact signed distance."""

    dim = 2

    def __init__(self, lo, hi) -> None:
        self.lo = np.asarray(lo, dtype=np.float64)
        self.hi = np.asarray(hi, dtype=np.float64)

    def distance(self, x: torch.Tensor) -> torch.Tensor:
        c = torch.as_tensor((self.lo + self.hi) / 2, dtype=x.dtype)
        h = torch.as_tensor((self.hi - self.lo) / 2, dtype=x.dtype)
        q = (x - c).abs() - h
        return q.clamp_min(0).norm(dim=-1) + q.amax(dim=-1).clamp_max(0)

    def exact_distance(self, x: np.ndarray) -> np.ndarray:
        c, h = (self.lo + self.hi) / 2, (self.hi - self.lo) / 2
        q = np.abs(np.asarray(x, dtype=np.float64) - c) - h
        return np.linalg.norm(np.maximum(q, 0), axis=-1) + np.minimum(q.max(axis=-1), 0)

    def surface_samples(self, n: int, rng: np.random.Generator) -> np.ndarray:
        return rng.uniform(self.lo, self.hi, (n, 2))

    def bounds(self):
        return self.lo, self.hi


class DiscGeodesic:
    """Exact shortest-path length around one disc (radius inflated by a margin): tangent + arc."""

    def __init__(self, center, radius: float) -> None:
        self.dof = 2
        self.c = torch.as_tensor(center, dtype=torch.float64)
        self.r = radius
        self.goals: torch.Tensor | None = None

    def set_goals(self, goals: torch.Tensor) -> None:
        self.goals = goals.detach()

    def _T(self, x: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
        c, r = self.c.to(x.dtype), self.r
        d = g - x
        t = (((c - x) * d).sum(-1) / (d * d).sum(-1).clamp_min(1e-12)).clamp(0, 1)
        blocked = ((x + t[..., None] * d - c).norm(dim=-1) < r)
        a, b = x - c, g - c
        da, db = a.norm(dim=-1).clamp_min(r * (1 + 1e-6)), b.norm(dim=-1).clamp_min(r * (1 + 1e-6))
        th = torch.acos(((a * b).sum(-1) / (da * db)).clamp(-1 + 1e-6, 1 - 1e-6))
        arc = (th - torch.acos((r / da).clamp_max(1 - 1e-6)) - torch.acos((r / db).clamp_max(1 - 1e-6))).clamp_min(0)
        around = (da**2 - r**2).sqrt() + (db**2 - r**2).sqrt() + r * arc
        return torch.where(blocked, around, (d.pow(2).sum(-1) + 1e-18).sqrt())

    def time(self, x: torch.Tensor) -> torch.Tensor:
        return self._T(x, self.goals.to(x.dtype)[:, None, :])

    def time_and_grad(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        with torch.enable_grad():
            xx = x.detach().clone().requires_grad_(True)
            T = self._T(xx, self.goals.to(x.dtype))
            (g,) = torch.autograd.grad(T.sum(), xx)
        return T.detach(), g


class GridFMMCost:
    """Obstacle-aware cost from scikit-fmm on an n x n grid of [-0.5, 0.5]^2 with speed
    clip(clearance / d_max, 0.1, 1), bilinearly interpolated (differentiable via grid_sample)."""

    def __init__(self, robot: PointRobot, n: int = 101, d_max: float = 0.05) -> None:
        self.dof, self.robot, self.n = 2, robot, n
        ax = np.linspace(-0.5, 0.5, n)
        X, Y = np.meshgrid(ax, ax, indexing="ij")
        self.pts = np.stack([X.ravel(), Y.ravel()], 1)
        c = robot.exact_clearance(self.pts).reshape(n, n)
        self.free = c > 0
        self.speed = np.clip(c / d_max, 0.1, 1.0)
        self.h = float(ax[1] - ax[0])
        self.grids: torch.Tensor | None = None

    def set_goals(self, goals: torch.Tensor) -> None:
        import skfmm

        out = []
        for g in goals.detach().double().numpy():
            phi = np.linalg.norm(self.pts - g, axis=1).reshape(self.n, self.n) - 1.5 * self.h
            phi = np.ma.MaskedArray(phi, ~self.free)
            T = skfmm.travel_time(phi, self.speed, dx=float(self.h))
            T = np.ma.filled(T, 10.0)
            near = np.linalg.norm(self.pts - g, axis=1).reshape(self.n, self.n) <= 1.5 * self.h
            T[near] = np.linalg.norm(self.pts - g, axis=1).reshape(self.n, self.n)[near]
            out.append(np.where(self.free, T, 10.0))
        self.grids = torch.as_tensor(np.stack(out))[:, None]  # (P, 1, n, n), dims (x, y)

    def time(self, x: torch.Tensor) -> torch.Tensor:
        g = self.grids.to(x.dtype)
        # grid_sample's grid is (W=x[..., 1]... ) so swap: input dims (H=x, W=y)
        xy = torch.stack([x[..., 1], x[..., 0]], -1) * 2.0
        return torch.nn.functional.grid_sample(g, xy[:, :, None, :], align_corners=True,
                                               padding_mode="border")[:, 0, :, 0]

    def time_and_grad(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        with torch.enable_grad():
            xx = x.detach().clone().requires_grad_(True)
            T = self.time(xx[:, None, :])[:, 0]
            (g,) = torch.autograd.grad(T.sum(), xx)
        return T.detach(), g


def wall_robot() -> PointRobot:
    """A wall across the middle with a gap at the top."""
    return PointRobot(Scene(2, [-0.5, -0.5], [0.5, 0.5], obstacles=[Box([-0.05, -0.5], [0.05, 0.3])]))


def free_robot() -> PointRobot:
    return PointRobot(Scene(2, [-0.5, -0.5], [0.5, 0.5]))


def disc_robot() -> PointRobot:
    return PointRobot(Scene(2, [-0.5, -0.5], [0.5, 0.5], obstacles=[Disc([0.0, 0.0], 0.15)]))


def arc_around_disc(seed: int, max_vertices: int) -> np.ndarray:
    """A random polyline of 3 to max_vertices - 1 vertices winding around disc_robot's disc
    (often, not always, clear of it)."""
    rng = np.random.default_rng(seed)
    a0 = rng.uniform(0, 2 * np.pi)
    ang = np.linspace(a0, a0 + rng.uniform(0.5, 1.8) * np.pi, int(rng.integers(3, max_vertices)))
    rad = rng.uniform(0.17, 0.45, len(ang))
    return np.stack([rad * np.cos(ang), rad * np.sin(ang)], 1)


def no_join(cfg_march: MarchConfig) -> MarchConfig:
    """Join only near the goal, so the planners really march (the free join ends at once)."""
    cfg_march.connect_radius = 0.03
    return cfg_march


def planners(robot, cost, join_far: bool = True):
    mm = MarchConfig() if join_far else no_join(MarchConfig())
    gm = MarchConfig(max_iters=400) if join_far else no_join(MarchConfig(max_iters=400))
    return [MPPIPlanner(robot, cost, MPPIConfig(march=mm)), GradientPlanner(robot, cost, GradientConfig(march=gm))]


def assert_valid(robot, r: PlanResult, start, goal) -> None:
    assert r.success, r.error
    assert validate_path(robot, r.path).valid
    np.testing.assert_allclose(r.path[0], start)
    np.testing.assert_allclose(r.path[-1], goal)


@pytest.mark.parametrize("join_far", [True, False])
def test_free_space_near_straight(join_far: bool) -> None:
    rob = free_robot()
    rng = np.random.default_rng(1)
    S = rng.uniform(-0.45, 0.45, (8, 2))
    G = rng.uniform(-0.45, 0.45, (8, 2))
    for pl in planners(rob, EuclideanCostToGo(2), join_far):
        res = pl.plan_batch(S, G)
        for s, g, r in zip(S, G, res):
            assert_valid(rob, r, s, g)
            assert r.length <= 1.02 * np.linalg.norm(g - s) + 1e-9
            assert r.planner == pl.name


def test_around_disc_with_geodesic_cost() -> None:
    rob = disc_robot()
    cost = DiscGeodesic([0.0, 0.0], 0.15 + 0.02)
    S = np.array([[-0.4, 0.0], [-0.4, 0.05], [0.0, -0.4], [-0.3, -0.3]])
    G = np.array([[0.4, 0.0], [0.4, -0.05], [0.0, 0.4], [0.3, 0.3]])
    for pl in planners(rob, cost, join_far=False):
        res = pl.plan_batch(S, G)
        for s, g, r in zip(S, G, res):
            assert_valid(rob, r, s, g)
            # never shorter than the true geodesic, and not far from it
            T = cost._T(torch.as_tensor(s), torch.as_tensor(g)).item()
            assert r.length <= 1.15 * T


def test_through_gap_with_grid_fmm_cost() -> None:
    rob = wall_robot()
    cost = GridFMMCost(rob)
    S = np.array([[-0.3, -0.2], [-0.4, -0.4], [-0.2, 0.1]])
    G = np.array([[0.3, -0.2], [0.4, -0.3], [0.2, 0.0]])
    for pl in planners(rob, cost, join_far=True):
        res = pl.plan_batch(S, G)
        for s, g, r in zip(S, G, res):
            assert_valid(rob, r, s, g)
            assert r.path[:, 1].max() > 0.3  # went through the gap


def test_batched_matches_single() -> None:
    rob = disc_robot()
    cost = DiscGeodesic([0.0, 0.0], 0.17)
    S = np.array([[-0.4, 0.01], [0.35, 0.35], [-0.45, -0.2]])
    G = np.array([[0.4, -0.02], [-0.35, -0.3], [-0.3, -0.1]])
    for pl in planners(rob, cost, join_far=False):
        batch = pl.plan_batch(S, G)
        for s, g, rb in zip(S, G, batch):
            r1 = pl.plan(s, g)
            assert r1.success == rb.success
            assert abs(r1.length - rb.length) < 0.1 * r1.length
            assert set(r1.info) == set(rb.info)


@pytest.mark.parametrize(
    "start, goal, msg",
    [
        ([0.0, 0.0, 0.0], [0.3, 0.3], "start must have 2 coordinates"),
        ([0.3, 0.3], [0.1], "goal must have 2 coordinates"),
        ([np.nan, 0.3], [0.3, 0.3], "start has non-finite"),
        ([0.3, 0.3], [np.inf, 0.3], "goal has non-finite"),
        ([0.7, 0.3], [0.3, 0.3], "start is out of bounds"),
        ([0.0, 0.05], [0.3, 0.3], "start is in collision"),
        ([0.3, 0.3], [0.1, 0.0], "goal is in collision"),
        (["a", "b"], [0.3, 0.3], "not numeric"),
    ],
)
def test_invalid_inputs(start, goal, msg) -> None:
    rob = disc_robot()
    for pl in planners(rob, DiscGeodesic([0, 0], 0.17)):
        r = pl.plan(np.array(start, dtype=object) if isinstance(start[0], str) else np.array(start), np.array(goal))
        assert not r.success and msg in r.error
    # one bad problem does not spoil the batch
    r = planners(rob, DiscGeodesic([0, 0], 0.17))[0].plan_batch(
        np.array([[0.0, 0.05], [-0.4, 0.0]]), np.array([[0.3, 0.3], [0.4, 0.0]]))
    assert not r[0].success and r[0].error == "start is in collision"
    assert r[1].success


class WaypointPlanner:
    """Backup for the fallback test: go via fixed waypoints, validate."""

    name = "waypoints"

    def __init__(self, robot, via) -> None:
        self.robot, self.via = robot, np.asarray(via, dtype=np.float64)
        self.calls = 0

    def plan(self, start, goal, time_limit=None) -> PlanResult:
        self.calls += 1
        path = np.vstack([start, self.via, goal])
        ok = validate_path(self.robot, path).valid
        return PlanResult(ok, path, 0.0, self.name, None if ok else "blocked", path_length(path))

    def plan_batch(self, starts, goals, time_limit=None):
        return [self.plan(s, g, time_limit) for s, g in zip(starts, goals)]


def test_fallback_uses_backup_when_primary_fails() -> None:
    # a wall across the middle with a gap at the top; the Euclidean cost points into the wall
    rob = wall_robot()
    prim = MPPIPlanner(rob, EuclideanCostToGo(2), MPPIConfig(march=MarchConfig(max_iters=40)))
    back = WaypointPlanner(rob, [[-0.2, 0.4], [0.2, 0.4]])
    fb = FallbackPlanner(prim, back)
    S = np.array([[-0.3, -0.2], [-0.3, 0.4]])
    G = np.array([[0.3, -0.2], [0.3, 0.4]])
    res = fb.plan_batch(S, G, time_limit=5.0)
    assert res[0].success and res[0].planner == "waypoints" and res[0].info["fallback"] is True
    assert res[1].success and res[1].planner == "mppi" and not res[1].info.get("fallback")
    assert back.calls == 1
    # input errors are not retried
    r = fb.plan(np.array([0.0, 0.0]), np.array([0.3, 0.3]))
    assert not r.success and "collision" in r.error and back.calls == 1


@pytest.mark.parametrize("probes", [0, 8])
def test_segments_clear_matches_validate(probes: int) -> None:
    rob = disc_robot()
    rng = np.random.default_rng(3)
    a = rob.scene.sample_free(200, rng)
    b = rob.scene.sample_free(200, rng)
    ok = segments_clear(rob, a, b, 1e-6, max_rounds=2000, probes=probes)
    ref = np.array([validate_path(rob, np.stack([p, q])).valid for p, q in zip(a, b)])
    assert (ok == ref).all()


def test_segments_clear_among_boxes_is_exact_and_agrees_with_tracing() -> None:
    """Among boxes a point robot's segments are decided exactly, without exact_clearance calls,
    with the verdicts of sphere tracing wherever tracing decides them; the shortcut's output
    on such a scene validates."""
    from ntrl_core.scene.boxes import Boxes

    rng = np.random.default_rng(4)
    boxes = Boxes(rng.uniform(-0.4, 0.4, (12, 3)), rng.uniform(0.05, 0.25, (12, 3)))
    rob = PointRobot(Scene(3, [-0.5] * 3, [0.5] * 3, [boxes]), radius=0.01)
    assert rob.exact_segments
    a = rob.scene.sample_free(300, rng, margin=0.02)
    b = rob.scene.sample_free(300, rng, margin=0.02)
    traced = segments_clear(rob, a, b, 1e-3, max_rounds=5000, probes=8, exact=False)
    calls = []
    exact = rob.exact_clearance
    rob.exact_clearance = lambda q: (calls.append(len(q)), exact(q))[1]
    got = segments_clear(rob, a, b, 1e-3, max_rounds=5000, probes=8)
    assert calls == [] and 0.1 < got.mean() < 0.9
    np.testing.assert_array_equal(got, traced)
    rob.exact_clearance = exact
    shortened = 0
    for p, q in zip(a[:60], b[:60]):  # two-segment paths through a random midpoint
        mid = 0.5 * (p + q) + rng.normal(scale=0.2, size=3)
        path = np.stack([p, np.clip(mid, -0.45, 0.45), q])
        if not validate_path(rob, path).valid:
            continue
        out = shortcut_path(rob, path, ShortcutConfig())
        assert validate_path(rob, out).valid and path_length(out) <= path_length(path) + 1e-12
        shortened += path_length(out) < path_length(path) - 1e-9
    assert shortened >= 5


def test_segments_clear_traces_only_the_gaps_the_probes_leave_open() -> None:
    """Segments running along a wall a few thousandths off it: with probes, only the gaps
    between probes are traced, each from its probed ends, so the same verdicts take several
    times fewer rounds of exact calls."""
    from ntrl_core.scene.boxes import Boxes

    rob = PointRobot(Scene(2, [-0.5, -0.5], [0.5, 0.5], [Boxes([[0.0, -0.05]], [[0.9, 0.1]])]))
    calls = []
    exact = rob.exact_clearance
    rob.exact_clearance = lambda q: (calls.append(len(q)), exact(q))[1]
    ys = np.array([2e-3, 3e-3, 5e-3, -1e-3])  # along the wall's top face ... into it
    a = np.stack([np.full(4, -0.4), ys], 1)
    b = np.stack([np.full(4, 0.4), ys], 1)
    verdicts, rounds = {}, {}
    for probes in (0, 8):
        calls.clear()
        verdicts[probes] = segments_clear(rob, a, b, 1e-3, max_rounds=5000, probes=probes, exact=False).tolist()
        rounds[probes] = len(calls)
    assert verdicts[0] == verdicts[8] == [True, True, True, False]
    assert rounds[8] * 4 < rounds[0]


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.floats(-0.49, 0.49), st.floats(-0.49, 0.49)), min_size=1, max_size=6))
def test_validate_path_is_exact_around_a_disc(pts) -> None:
    # the disc is convex and the walls are planes, so the least clearance along a segment is at
    # the point nearest the disc's centre or at an end point: the exact answer to compare with
    rob = disc_robot()
    path = np.array(pts, dtype=np.float64)
    a, b = (path[:-1], path[1:]) if len(path) > 1 else (path, path)
    d = b - a
    t = np.clip(-(a * d).sum(1) / np.maximum((d * d).sum(1), 1e-300), 0.0, 1.0)
    near = a + t[:, None] * d
    least = min(rob.exact_clearance(near).min(), rob.exact_clearance(path).min())
    assume(abs(least - 1e-6) > 1e-4)
    v = validate_path(rob, path)
    assert v.valid == (least > 1e-6)
    if v.valid:
        assert v.min_clearance >= least - 1e-12


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(st.floats(-0.49, 0.49), st.floats(-0.49, 0.49)), min_size=2, max_size=12),
       st.integers(0, 3))
def test_shortcut_never_longer_and_valid(pts, passes) -> None:
    rob = free_robot()
    path = np.array(pts, dtype=np.float64)
    out = shortcut_path(rob, path, ShortcutConfig(random_passes=passes), np.random.default_rng(0))
    assert path_length(out) <= path_length(path) + 1e-9
    np.testing.assert_allclose(out[0], path[0])
    np.testing.assert_allclose(out[-1], path[-1])
    assert validate_path(rob, out).valid


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 10_000))
def test_shortcut_keeps_validity_around_disc(seed) -> None:
    rob = disc_robot()
    rng = np.random.default_rng(seed)
    # a valid random polyline: a ring of points around the disc
    a0 = rng.uniform(0, np.pi)
    ang = np.linspace(a0, a0 + rng.uniform(0.5, 1.5) * np.pi, 12)
    rad = rng.uniform(0.18, 0.45, len(ang))
    path = np.stack([rad * np.cos(ang), rad * np.sin(ang)], 1)
    if not validate_path(rob, path).valid:
        return
    out = shortcut_path(rob, path, ShortcutConfig(random_passes=2), rng)
    assert path_length(out) <= path_length(path) + 1e-9
    assert validate_path(rob, out).valid


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 10_000))
def test_all_pairs_pass_is_valid_and_no_longer_than_greedy(seed) -> None:
    # the shortest polyline over the clear vertex pairs: the greedy pass's polyline is one of
    # those, so it can only be shorter; and every new segment is certified
    from ntrl_core.planners.shortcut import _all_pairs, _greedy

    rob = disc_robot()
    path = arc_around_disc(seed, 16)
    if not validate_path(rob, path).valid:
        return
    cfg = ShortcutConfig()
    best, greedy = _all_pairs(rob, path, cfg), _greedy(rob, path, cfg)
    np.testing.assert_array_equal(best[[0, -1]], path[[0, -1]])
    assert validate_path(rob, best).valid
    assert path_length(best) <= path_length(greedy) + 1e-12
    # its vertices are the input's, in order
    pos = [int(np.nonzero((path == v).all(axis=1))[0][0]) for v in best]
    assert pos == sorted(pos)


def test_all_pairs_pass_finds_what_greedy_misses() -> None:
    # around a disc of radius 0.15 at the origin: the start sees vertex 2 (the farthest it sees,
    # greedy's pick) but not the goal; vertex 1, just over the disc, sees the goal. Greedy keeps
    # 0-2-3 (1.21), the shortest polyline is 0-1-3 (0.89)
    from ntrl_core.planners.shortcut import _all_pairs, _greedy

    rob = disc_robot()
    path = np.array([[-0.4, 0.0], [0.0, 0.2], [-0.1, 0.45], [0.4, 0.0]])
    assert validate_path(rob, path).valid
    cfg = ShortcutConfig()
    np.testing.assert_array_equal(_greedy(rob, path, cfg), path[[0, 2, 3]])
    np.testing.assert_array_equal(_all_pairs(rob, path, cfg), path[[0, 1, 3]])


def test_default_shortcut_cuts_the_corners_the_greedy_pass_keeps() -> None:
    # a wide arc around the disc, as a field that prefers clearance draws it: the vertex pass can
    # only keep some of its vertices; the windowed passes, and the random ones each on its own,
    # pull the path in towards the disc
    rob = disc_robot()
    ang = np.linspace(np.pi, 0.0, 13)
    path = np.stack([0.4 * np.cos(ang), 0.4 * np.sin(ang)], 1)
    greedy = path_length(shortcut_path(rob, path, ShortcutConfig(random_passes=0, window_passes=0)))
    for cfg in (ShortcutConfig(), ShortcutConfig(random_passes=0), ShortcutConfig(window_passes=0)):
        out = shortcut_path(rob, path, cfg, np.random.default_rng(0))
        assert validate_path(rob, out).valid
        assert path_length(out) < 0.97 * greedy


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 10_000), st.integers(1, 3), st.integers(2, 9))
def test_window_pass_is_valid_and_never_longer(seed, points, window) -> None:
    # the dense path's own segments are among the candidates, so the shortest polyline through
    # the clear pairs is never longer than the input, and each new segment is certified
    from ntrl_core.planners.shortcut import _window_pass

    rob = disc_robot()
    path = arc_around_disc(seed, 10)
    if not validate_path(rob, path).valid:
        return
    out = _window_pass(rob, path, ShortcutConfig(window_points=points, window=window))
    np.testing.assert_array_equal(out[[0, -1]], path[[0, -1]])
    assert validate_path(rob, out).valid
    assert path_length(out) <= path_length(path) + 1e-12


def test_window_pass_cuts_a_corner_the_vertex_pass_keeps() -> None:
    # an L around the disc's corner side: the start-goal chord crosses the disc, so the vertex
    # pass keeps the corner (length 1.6). With 3 inner points per segment the windowed pass
    # finds chords that clear the disc, such as (-0.4, -0.4) -> (0.4, 0) (1.294 in all); its
    # vertices lie on the input path
    from ntrl_core.planners.shortcut import _all_pairs, _window_pass

    rob = disc_robot()  # radius 0.15 at the origin
    path = np.array([[-0.4, -0.4], [0.4, -0.4], [0.4, 0.4]])
    cfg = ShortcutConfig(window_points=3, window=8)
    np.testing.assert_array_equal(_all_pairs(rob, path, cfg), path)
    out = _window_pass(rob, path, cfg)
    assert validate_path(rob, out).valid
    assert path_length(out) <= 1.2945
    on_first = np.isclose(out[:, 1], -0.4) & (out[:, 0] >= -0.4 - 1e-12)
    on_second = np.isclose(out[:, 0], 0.4) & (out[:, 1] <= 0.4 + 1e-12)
    assert np.all(on_first | on_second)
    # a second pass densifies the new segments and pulls the path further in
    again = _window_pass(rob, out, cfg)
    assert validate_path(rob, again).valid
    assert path_length(again) < path_length(out) - 1e-3


def test_window_pass_settings_at_their_limits() -> None:
    # no inner points: a windowed vertex pass, which skips vertex 2 (0.0, -0.4) -> (0.4, 0.4)
    # clears the disc); a window under 2 pairs nothing; a negative count of points is refused
    from ntrl_core.planners.shortcut import _window_pass

    rob = disc_robot()
    path = np.array([[-0.4, -0.4], [0.0, -0.4], [0.4, -0.4], [0.4, 0.4]])
    out = _window_pass(rob, path, ShortcutConfig(window_points=0, window=8))
    assert validate_path(rob, out).valid
    np.testing.assert_array_equal(out, path[[0, 1, 3]])
    np.testing.assert_array_equal(_window_pass(rob, path, ShortcutConfig(window=1)), path)
    with pytest.raises(ValueError, match="window_points"):
        _window_pass(rob, path, ShortcutConfig(window_points=-1))


def test_corner_pairs_straddle_an_inner_vertex_within_their_width() -> None:
    # an L in free space: with every pair around the corner, one pass replaces the corner by a
    # chord whose ends lie within corner_width of the path's length from it
    from ntrl_core.planners.shortcut import _random_pass

    rob = free_robot()
    path = np.array([[-0.4, -0.4], [0.4, -0.4], [0.4, 0.4]])
    total = path_length(path)
    for seed in range(5):
        cfg = ShortcutConfig(corner_fraction=1.0, corner_width=0.1)
        out = _random_pass(rob, path, cfg, np.random.default_rng(seed))
        assert len(out) == 4 and path_length(out) < total
        corner = path[1]
        assert np.all(np.abs(out[1:3] - corner).sum(axis=1) <= 0.1 * total + 1e-12)


def test_time_limit_respected() -> None:
    rob = disc_robot()
    pl = MPPIPlanner(rob, EuclideanCostToGo(2), MPPIConfig(march=MarchConfig(max_iters=100_000)))
    t0 = time.perf_counter()
    r = pl.plan(np.array([-0.4, 0.0]), np.array([0.4, 0.0]), time_limit=0.3)
    assert time.perf_counter() - t0 < 1.5
    assert not r.success or validate_path(rob, r.path).valid


@pytest.mark.parametrize("good_cost", [True, False])
def test_tguided_rrt_through_gap(good_cost: bool) -> None:
    rob = wall_robot()
    cost = GridFMMCost(rob) if good_cost else EuclideanCostToGo(2)
    pl = TGuidedRRT(rob, cost, TGuidedRRTConfig(seed=1))
    S = np.array([[-0.3, -0.2], [-0.4, -0.4]])
    G = np.array([[0.3, -0.2], [0.4, -0.3]])
    for s, g, r in zip(S, G, pl.plan_batch(S, G, time_limit=10.0)):
        assert_valid(rob, r, s, g)
        assert r.planner == "tguided_rrt"
    assert pl.plan(np.array([0.0, 0.0]), np.array([0.3, 0.3])).error == "start is in collision"


def test_fallback_with_tguided_rrt_backup() -> None:
    rob = wall_robot()
    prim = GradientPlanner(rob, EuclideanCostToGo(2), GradientConfig(march=MarchConfig(max_iters=30)))
    fb = FallbackPlanner(prim, TGuidedRRT(rob, EuclideanCostToGo(2)))
    r = fb.plan(np.array([-0.3, -0.2]), np.array([0.3, -0.2]), time_limit=10.0)
    assert_valid(rob, r, [-0.3, -0.2], [0.3, -0.2])
    assert r.planner == "tguided_rrt" and r.info["fallback"] and "gradient" in fb.name


@pytest.mark.parametrize("make", [
    lambda rob, c: MPPIPlanner(rob, c), lambda rob, c: GradientPlanner(rob, c), lambda rob, c: TGuidedRRT(rob, c)])
def test_edge_cases_3d(make) -> None:
    rob = PointRobot(Scene(3, [0, 0, 0], [2, 1, 1]))  # unit bounds x in +-0.5, y, z in +-0.25
    pl = make(rob, EuclideanCostToGo(3))
    q = np.array([0.1, 0.1, 0.1])
    r = pl.plan(q, q)
    assert r.success and r.length == 0.0
    assert pl.plan_batch(np.zeros((0, 3)), np.zeros((0, 3))) == []
    r = pl.plan(np.array([-0.4, -0.2, -0.2]), np.array([0.4, 0.2, 0.2]))
    assert r.success and validate_path(rob, r.path).valid
    assert "out of bounds" in pl.plan(np.array([0.0, 0.3, 0.0]), q).error
    res = pl.plan_batch(np.zeros((2, 3)), np.zeros((3, 3)))
    assert all(not x.success for x in res)


class BrokenCost(EuclideanCostToGo):
    def time(self, x):
        raise RuntimeError("field exploded")

    def time_and_grad(self, x):
        raise RuntimeError("field exploded")


def test_broken_cost_reports_error() -> None:
    rob = wall_robot()
    for pl in planners(rob, BrokenCost(2), join_far=False):
        res = pl.plan_batch(np.array([[-0.3, -0.2], [0.0, 0.0]]), np.array([[0.3, -0.2], [0.3, 0.3]]))
        assert not res[0].success and "field exploded" in res[0].error
        assert res[1].error == "start is in collision"


def test_fallback_gives_the_primary_only_its_share_of_the_time_limit() -> None:
    from ntrl_core.planners.fallback import FallbackPlanner

    seen = {}

    class Recorder:
        name = "recorder"

        def plan_batch(self, starts, goals, time_limit=None):
            seen["limit"] = time_limit
            return [PlanResult(False, np.asarray(starts)[p][None], 0.0, self.name, error="nope",
                               info={"latency_s": 0.0}) for p in range(len(starts))]

        def plan(self, start, goal, time_limit=None):
            seen["backup_limit"] = time_limit
            return PlanResult(True, np.stack([start, goal]), 0.0, "backup", length=1.0)

    fb = FallbackPlanner(Recorder(), Recorder(), primary_fraction=0.25)
    r = fb.plan(np.zeros(2), np.ones(2), 4.0)
    assert seen["limit"] == pytest.approx(1.0) and seen["backup_limit"] == pytest.approx(4.0)
    assert r.success and r.planner == "backup" and r.info["fallback"]


@pytest.mark.parametrize("kind", ["gradient", "mppi"])
def test_long_steps_along_a_wall_are_certified_and_fewer(kind: str) -> None:
    """Along a wall the clearance bound alone makes steps short (0.027 for the gradient planner,
    1.8x the clearance for MPPI's sampled actions); the long steps (3x / 4x, each certified by
    clearance samples) get there in far fewer iterations, only they go beyond that bound, and
    the raw path, unshortcut, still validates densely."""
    from ntrl_core.scene.boxes import Boxes

    rob = PointRobot(Scene(2, [-0.5, -0.5], [0.5, 0.5], [Boxes([[0.0, -0.05]], [[0.9, 0.1]])]))
    s, g = np.array([-0.4, 0.03]), np.array([0.4, 0.03])
    march = MarchConfig(connect_radius=0.05, bidirectional=False, stall_window=0)
    Planner, Config, gain, fewer = ((GradientPlanner, GradientConfig, 3.0, 2.5) if kind == "gradient"
                                    else (MPPIPlanner, MPPIConfig, 4.0, 1.25))
    out = {}
    for k in (0.0, gain):
        out[k] = Planner(rob, EuclideanCostToGo(2), Config(long_gain=k, march=march, shortcut=None)).plan(s, g)
        assert out[k].success, out[k].error
        assert validate_path(rob, out[k].path).valid
        p = out[k].path[:-1]  # the last segment is the goal join
        cfg = Config()
        bound = np.minimum(cfg.step_gain * rob.exact_clearance(p[:-1]) / rob.lipschitz, cfg.max_step)
        assert (np.linalg.norm(np.diff(p, axis=0), axis=1) > 1.01 * bound).any() == (k > 0)
    assert out[0.0].info["iterations"] >= fewer * out[gain].info["iterations"]


def test_segment_certificate_across_along_and_grazing_a_wall() -> None:
    from ntrl_core.scene.boxes import Boxes

    rob = PointRobot(Scene(2, [-0.5, -0.5], [0.5, 0.5], [Boxes([[0.0, -0.05]], [[0.9, 0.1]])]))
    x = np.array([[-0.2, 0.03], [-0.2, 0.03], [-0.2, 0.003]])
    u = np.array([[0.0, -1.0], [1.0, 0.0], [1.0, 0.0]])
    ok, _ = segments_certified_np(rob, x, x + 0.09 * u, margin=2e-3)
    assert ok.tolist() == [False, True, False]  # across no, along yes, within the margin no


def test_segment_certificates_agree_on_the_numpy_and_the_torch_path() -> None:
    """Robots whose exact clearance is cheap certify sampled segments in numpy (float64, exact
    geometry); the others through torch. Both give the same verdicts and clearances."""
    from ntrl_core.scene.boxes import Boxes

    class TorchOnly(PointRobot):
        exact_is_cheap = False

    rng = np.random.default_rng(0)
    scene = Scene(3, [0, 0, 0], [2, 2, 1], [Boxes(rng.uniform(0.2, 1.8, (8, 3)), rng.uniform(0.1, 0.5, (8, 3)))])
    fast, slow = PointRobot(scene), TorchOnly(scene)
    assert fast.exact_is_cheap and not slow.exact_is_cheap
    assert not PointRobot(Scene(2, [-1, -1], [1, 1], [Disc([0, 0], 0.3)])).exact_is_cheap
    x = rng.uniform(fast.lower, fast.upper, (200, 3)).astype(np.float32).astype(np.float64)
    y = rng.uniform(fast.lower, fast.upper, (200, 3)).astype(np.float32).astype(np.float64)
    ok_f, c_f = segments_certified_np(fast, x, y, 2e-3, 16)
    ok_s, c_s = segments_certified_np(slow, x, y, 2e-3, 16)
    assert c_f.dtype == c_s.dtype == np.float64 and c_f.shape == (200, 16)
    np.testing.assert_allclose(c_f, c_s, rtol=0, atol=1e-6)
    assert 20 < int(ok_f.sum()) < 180  # a mix of clear and blocked segments
    assert ok_f.tolist() == ok_s.tolist()  # (no sample lies within rounding of its threshold)


def test_coarse_first_segment_certificate_is_the_full_one_or_the_coarse_one_and_sound() -> None:
    """stride > 1 draws every stride-th sample first: its verdict is the n-sample one or, where
    the coarse samples alone clear their wider bound, theirs; both keep the margin along the
    whole segment (checked densely), and the drawn samples' clearances are the full ones."""
    from ntrl_core.scene.boxes import Boxes

    rng = np.random.default_rng(1)
    scene = Scene(2, [0, 0], [2, 2], [Boxes(rng.uniform(0.2, 1.8, (12, 2)), rng.uniform(0.02, 0.3, (12, 2)))])
    rob = PointRobot(scene)
    x = rng.uniform(rob.lower, rob.upper, (400, 2))
    y = x + rng.normal(0, 0.4, (400, 2))
    n, k, m = 33, 4, 2e-3
    ok_full, c_full = segments_certified_np(rob, x, y, m, n)
    ok_coarse, _ = segments_certified_np(rob, x, y, m, (n - 1) // k + 1)
    ok, c = segments_certified_np(rob, x, y, m, n, stride=k)
    assert ok.tolist() == (ok_full | ok_coarse).tolist()
    assert 40 < int(ok.sum()) < 360  # a mix of clear and blocked segments
    drawn = ~np.isnan(c)
    assert drawn[:, ::k].all() and drawn.sum() < 0.6 * c.size  # most segments need the coarse samples only
    np.testing.assert_allclose(c[drawn], c_full[drawn], rtol=0, atol=1e-6)  # (batches past 2048 go float32)
    t = np.linspace(0, 1, 2001)
    dense = rob.exact_clearance((x[ok, None] + t[None, :, None] * (y - x)[ok, None]).reshape(-1, 2))
    assert dense.min() > m
    # a stride that does not divide n - 1 falls back to the plain n-sample test
    plain = segments_certified_np(rob, x, y, m, 32)[0]
    assert (segments_certified_np(rob, x, y, m, 32, stride=4)[0] == plain).all()


def test_clearance_np_takes_the_exact_path_for_few_points_and_torch_for_many() -> None:
    """The numpy steps' clearance: exact float64 numpy up to a few thousand points, the robot's
    torch clearance beyond (faster there, and exact for these obstacles); the same values, and
    robots without a cheap exact clearance always take torch."""
    from ntrl_core.planners.march import clearance_np
    from ntrl_core.scene.base import EXACT_NUMPY_MAX as _EXACT_MAX
    from ntrl_core.scene.boxes import Boxes

    class TorchOnly(PointRobot):
        exact_is_cheap = False

    rng = np.random.default_rng(1)
    scene = Scene(3, [0, 0, 0], [2, 2, 1], [Boxes(rng.uniform(0.2, 1.8, (8, 3)), rng.uniform(0.1, 0.5, (8, 3)))])
    rob = PointRobot(scene)
    x = rng.uniform(rob.lower, rob.upper, (_EXACT_MAX + 500, 3))
    want = rob.exact_clearance(x)
    calls = []
    inner = rob.clearance
    rob.clearance = lambda q: (calls.append(len(q)), inner(q))[1]
    np.testing.assert_array_equal(clearance_np(rob, x[:_EXACT_MAX]), want[:_EXACT_MAX])
    assert calls == []
    np.testing.assert_allclose(clearance_np(rob, x), want, atol=1e-6)
    assert calls == [len(x)]
    np.testing.assert_allclose(clearance_np(TorchOnly(scene), x[:10]), want[:10], atol=1e-6)


@pytest.mark.parametrize("m,dof", [(19, 2), (19, 3), (11, 3), (7, 6)])
def test_spread_directions_are_unit_far_apart_and_turned_rigidly(m, dof) -> None:
    """MPPI's spread directions: unit vectors, in 2D evenly spaced on the circle, elsewhere much
    farther apart than random ones (the smallest angle between two); the bank turns the whole
    set by orthogonal maps, which keep every angle; and the maps are not all alike."""
    from ntrl_core.planners.mppi import spread_bank, spread_directions

    def least_angle(x):
        c = x @ x.T
        np.fill_diagonal(c, -1.0)
        return np.degrees(np.arccos(np.clip(c.max(), -1, 1)))

    x = spread_directions(m, dof)
    assert x.shape == (m, dof) and not x.flags.writeable
    np.testing.assert_allclose(np.linalg.norm(x, axis=1), 1.0, atol=1e-12)
    if dof == 2:
        assert least_angle(x) == pytest.approx(360.0 / m)
    else:
        rng = np.random.default_rng(0)
        rand = [least_angle(v / np.linalg.norm(v, axis=1, keepdims=True)) for v in rng.standard_normal((50, m, dof))]
        assert least_angle(x) > 1.5 * np.median(rand)
    bank = spread_bank(m, dof)
    assert bank.shape[1:] == (m, dof) and len(bank) >= 64
    for turned in bank[:10]:
        np.testing.assert_allclose(turned @ turned.T, x @ x.T, atol=1e-12)  # the same angles
    assert np.abs(bank[0] - bank[1]).max() > 0.1


@pytest.mark.parametrize("spread", [True, False])
def test_mppi_plans_around_a_disc_with_spread_or_gaussian_rollouts(spread) -> None:
    """Either kind of draw plans around the disc, and each draws only its own kind: the spread
    one picks rotations (integers), never Gaussian noise, the other the reverse."""

    class OnlyDraws:  # the planner's generator, refusing the kind of draw the setting must not use
        def __init__(self, rng, refused):
            self.rng, self.refused = rng, refused

        def __getattr__(self, name):
            if name == self.refused:
                raise AssertionError(f"{name} drawn with spread={spread}")
            return getattr(self.rng, name)

    rob = disc_robot()
    pl = MPPIPlanner(rob, EuclideanCostToGo(2), MPPIConfig(spread=spread, march=no_join(MarchConfig())))
    pl.rng = OnlyDraws(pl.rng, "standard_normal" if spread else "integers")
    for s, g in [([-0.3, 0.01], [0.3, 0.0]), ([0.0, -0.35], [0.02, 0.35])]:
        r = pl.plan(np.array(s), np.array(g), time_limit=10.0)
        assert_valid(rob, r, s, g)
        assert r.info["iterations"] > 3  # it marched, around the disc


def test_mppi_applied_steps_are_certified_long_held_or_plain() -> None:
    """MPPI's step certificate (one clearance call for the long steps, the end balls and the
    samples): whatever action comes in, the applied step keeps the margin along its whole length
    (checked densely); saturated actions along free space get stretched, actions into a wall
    are held (or, given the rollouts, replaced by the cheapest covered rollout step), and short
    ones pass unchanged."""
    from ntrl_core.planners.march import step_limit
    from ntrl_core.scene.boxes import Boxes

    rng = np.random.default_rng(3)
    scene = Scene(2, [0, 0], [2, 2], [Boxes(rng.uniform(0.2, 1.8, (12, 2)), rng.uniform(0.02, 0.3, (12, 2)))])
    rob = PointRobot(scene)
    pl = MPPIPlanner(rob, EuclideanCostToGo(2))
    cfg, m = pl.cfg, pl.cfg.march.margin
    x = scene.sample_free(3000, rng, margin=0.003)
    free = rob.exact_clearance(x) / rob.lipschitz
    to_goal = rng.uniform(0.0, 0.5, len(x))
    r = step_limit(free, cfg.step_gain, cfg.min_step, cfg.max_step, to_goal)
    d = rng.standard_normal(x.shape)
    u0 = d / np.linalg.norm(d, axis=1, keepdims=True) * (r * rng.choice([0.3, 0.95, 1.0], len(x)))[:, None]
    step = np.linalg.norm(u0, axis=1)
    out = pl._certified(x, x + u0, u0, step, free, to_goal, r)
    t = np.linspace(0, 1, 401)
    dense = rob.exact_clearance((x[:, None] + t[None, :, None] * (out - x)[:, None]).reshape(-1, 2))
    assert dense.reshape(len(x), -1).min() > m - 1e-12
    moved = np.linalg.norm(out - x, axis=1)
    held, long = moved == 0, moved > 1.01 * step
    plain = np.isclose(moved, step, rtol=0, atol=1e-12)
    assert (held | long | plain).all()
    assert held.sum() > 30 and long.sum() > 300 and plain.sum() > 300
    assert (moved[long] <= cfg.long_max_step + 1e-12).all()
    short = step <= free - m  # inside the free ball: never checked, never changed
    assert plain[short & (step < cfg.long_saturation * r)].all()
    # with the rollouts given, a held row takes its cheapest rollout step that the end balls cover
    K = 8
    d = rng.standard_normal((len(x), K, 2))
    U1 = d / np.linalg.norm(d, axis=-1, keepdims=True) * (r[:, None] * rng.uniform(0.2, 1.0, (len(x), K)))[..., None]
    c1 = rob.exact_clearance((x[:, None] + U1).reshape(-1, 2)).reshape(len(x), K)
    cost = rng.uniform(size=(len(x), K))
    out2 = pl._certified(x, x + u0, u0, step, free, to_goal, r, (U1, c1, cost))
    assert (out2[~held] == out[~held]).all()
    dense = rob.exact_clearance((x[:, None] + t[None, :, None] * (out2 - x)[:, None]).reshape(-1, 2))
    assert dense.reshape(len(x), -1).min() > m - 1e-12
    n1 = np.linalg.norm(U1, axis=-1)
    covered = (c1 > m) & (n1 <= free[:, None] + c1 / rob.lipschitz)
    rescued = held & covered.any(axis=1)
    assert rescued.sum() > 10 and (out2[held & ~rescued] == x[held & ~rescued]).all()
    best = np.where(covered, cost, np.inf).argmin(axis=1)
    np.testing.assert_array_equal(out2[rescued], (x + U1[np.arange(len(x)), best])[rescued])


def test_field_planners_hand_their_tensors_to_the_costs_device() -> None:
    """A field elsewhere than the CPU gets every query there (the march itself stays on the
    host): a cost on torch's "meta" device (shapes, no data) records the device of each tensor
    it is handed and answers on the host. A cost that names no device gets CPU tensors."""
    from ntrl_core.run import make_planner

    class OnMeta:
        dof, device = 2, "meta"

        def __init__(self) -> None:
            self.seen: set[str] = set()

        def _note(self, t: torch.Tensor) -> tuple[int, ...]:
            self.seen.add(t.device.type)
            return tuple(t.shape)

        def set_goals(self, goals):
            self._note(goals)

        def keep_goals(self, keep):
            self._note(keep)

        def time(self, x):
            return torch.ones(self._note(x)[:-1])  # flat: the planners wander, that is all

        def time_and_grad(self, x):
            p, d = self._note(x)
            return torch.ones(p), torch.ones(p, d)

    rob = free_robot()
    S, G = np.array([[-0.4, 0.0], [0.0, -0.4]]), np.array([[0.4, 0.0], [0.0, 0.4]])
    for name in ("mppi", "gradient", "fallback"):
        cost = OnMeta()
        pl = make_planner(name, rob, None, cost)
        inner = pl.primary if name == "fallback" else pl
        assert inner.cfg.march.device == "meta"
        inner.cfg.march = no_join(inner.cfg.march)  # so that it steps (and queries) before it joins
        inner.cfg.march.max_iters = 5
        inner.plan_batch(S, G, time_limit=2.0)
        assert cost.seen == {"meta"}, (name, cost.seen)
    assert make_planner("mppi", rob, None, EuclideanCostToGo(2)).cfg.march.device == "cpu"
    assert make_planner("gradient", rob, None, EuclideanCostToGo(2)).cfg.march.device == "cpu"
