"""PlanService: the PlanPath logic on message objects, over a tiny trained 3D gantry run."""
import re
import time
from types import SimpleNamespace as NS

import numpy as np
import pytest

from ntrl_core.cli import main
from ntrl_core.planners.base import PlanResult
from ntrl_core.run import Run
from ntrl_core.validate import validate_path
from ntrl_ros.conversions import joint_state_msg, seconds, xyz_to_pointcloud2
from ntrl_ros.interfaces import MsgFactory, typestore
from ntrl_ros.planning import ErrorCode, PlanService, PlanServiceConfig, make_request, time_parameterize

# a wall across y at x = 1, from the floor to z = 1.4: the gantry must go over it
SCENE = """dim: 3
bounds: [[0, 0, 0], [2, 2, 2]]
kind: c3d
boxes:
  - {center: [1.0, 1.0, 0.7], size: [0.3, 2.0, 1.4]}
"""
TINY = """model: {n_freq: 16, width: 32, blocks: 1, latent: 64}
samples: {n_pairs: 3000}
train: {batch_size: 256, steps_per_epoch: 4, lr: 0.003}
"""
NAMES = ["x", "y", "z"]
START, GOAL = np.array([0.4, 1.0, 0.5]), np.array([1.6, 1.0, 0.5])


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    d = tmp_path_factory.mktemp("ros_run")
    (d / "scene.yaml").write_text(SCENE)
    (d / "tiny.yaml").write_text(TINY)
    rc = main(["train", str(d / "scene.yaml"), "--out", str(d / "run"), "--config", str(d / "tiny.yaml"),
               "--epochs", "2", "--seed", "1", "--quiet"])
    assert rc == 0
    return Run.load(d / "run")


@pytest.fixture(scope="module")
def service(run):
    return PlanService(run, config=PlanServiceConfig(max_velocity=(0.5, 0.4, 0.3), default_planning_time=10.0))


def check_trajectory(run, resp, start, goal, vmax):
    tr = resp.trajectory
    assert list(tr.joint_names) == NAMES
    q = np.array([p.positions for p in tr.points])
    t = np.array([seconds(p.time_from_start) for p in tr.points])
    assert all(0 <= p.time_from_start.nanosec < 1_000_000_000 for p in tr.points)
    np.testing.assert_allclose(q[0], start, atol=1e-12)
    np.testing.assert_allclose(q[-1], goal, atol=1e-12)
    assert t[0] == 0 and np.all(np.diff(t) > 0)
    speed = np.abs(np.diff(q, axis=0)) / np.diff(t)[:, None]
    assert np.all(speed <= np.asarray(vmax) * (1 + 1e-6) + 1e-6)
    assert validate_path(run.robot, run.robot.to_unit(q)).valid
    return q, t


@pytest.mark.parametrize("planner", ["rrtconnect", "fmm", "fallback"])
def test_complete_planners_succeed_with_a_valid_timed_trajectory(service, run, planner):
    # fallback: the tiny field's MPPI rarely arrives, so it uses its share, then RRT-Connect
    limit = 1.0 if planner == "fallback" else 10.0
    resp = service.handle(make_request(START, GOAL, NAMES, planner=planner, allowed_planning_time=limit))
    assert resp.error_code == ErrorCode.SUCCESS, resp.message
    assert resp.planning_time > 0 and resp.planner
    q, _ = check_trajectory(run, resp, START, GOAL, (0.5, 0.4, 0.3))
    assert q[:, 2].max() > 1.4  # over the wall
    store = typestore()  # the response serialises as the srv's response type
    raw = store.serialize_cdr(resp, resp.__msgtype__)
    assert len(store.deserialize_cdr(bytes(raw), resp.__msgtype__).trajectory.points) == len(q)


def test_joint_order_in_request_does_not_matter_and_default_planner(service, run):
    f = MsgFactory()
    order = [2, 0, 1]
    req = f.new("ntrl_msgs/srv/PlanPath_Request",
                start=joint_state_msg([NAMES[i] for i in order], START[order]),
                goal=joint_state_msg([NAMES[i] for i in order], GOAL[order]), planner="rrtconnect")
    resp = service.handle(req)
    assert resp.error_code == ErrorCode.SUCCESS, resp.message
    check_trajectory(run, resp, START, GOAL, (0.5, 0.4, 0.3))


def test_response_filled_in_place_and_event(service):
    req = make_request(START, GOAL, NAMES, planner="rrtconnect")
    resp = MsgFactory().new("ntrl_msgs/srv/PlanPath_Response")
    out = service.handle(req, resp)
    assert out is resp and resp.error_code == ErrorCode.SUCCESS
    ev = service.event(req, resp, time.time(), service.last_latency)
    assert ev.error_code == ErrorCode.SUCCESS and ev.latency > 0 and ev.requested_planner == "rrtconnect"
    store = typestore()
    back = store.deserialize_cdr(bytes(store.serialize_cdr(ev, ev.__msgtype__)), ev.__msgtype__)
    assert len(back.trajectory.points) == len(resp.trajectory.points)


def _req(start=START, goal=GOAL, **kw):
    return make_request(start, goal, NAMES, **{"planner": "rrtconnect", **kw})


@pytest.mark.parametrize("req, code, match", [
    (lambda: _req(planner="astar"), ErrorCode.UNKNOWN_PLANNER, "unknown planner"),
    (lambda: _req(allowed_planning_time=-1.0), ErrorCode.INVALID_REQUEST, "allowed_planning_time"),
    (lambda: _req(allowed_planning_time=float("nan")), ErrorCode.INVALID_REQUEST, "allowed_planning_time"),
    (lambda: _req(start=[0.4, 1.0, np.nan]), ErrorCode.INVALID_ROBOT_STATE, "start: non-finite"),
    (lambda: _req(goal=[np.inf, 1.0, 0.5]), ErrorCode.INVALID_GOAL_CONSTRAINTS, "goal: non-finite"),
    (lambda: _req(start=[2.5, 1.0, 0.5]), ErrorCode.START_STATE_INVALID, "outside the joint limits .* on x"),
    (lambda: _req(goal=[1.6, 1.0, -0.1]), ErrorCode.GOAL_STATE_INVALID, "outside the joint limits .* on z"),
    (lambda: _req(start=[1.0, 1.0, 0.5]), ErrorCode.START_STATE_IN_COLLISION, "start .* in collision"),
    (lambda: _req(goal=[1.05, 0.5, 1.0]), ErrorCode.GOAL_IN_COLLISION, "goal .* in collision"),
])
def test_request_checks(service, req, code, match):
    resp = service.handle(req())
    assert resp.error_code == code
    assert re.search(match, resp.message), resp.message
    assert len(resp.trajectory.points) == 0 and list(resp.trajectory.joint_names) == NAMES


def test_malformed_joint_states(service):
    f = MsgFactory()
    cases = [
        (joint_state_msg(["x", "y"], [0.4, 1.0]), "missing"),
        (joint_state_msg(["x", "y", "z", "w"], [0.4, 1.0, 0.5, 0.0]), "unknown"),
        (joint_state_msg(["x", "x", "z"], [0.4, 1.0, 0.5]), "duplicate"),
        (f.new("sensor_msgs/msg/JointState", name=NAMES, position=f.float64s([0.4, 1.0])), "positions"),
    ]
    for js, match in cases:
        req = _req()
        req.start = js
        resp = service.handle(req)
        assert resp.error_code == ErrorCode.INVALID_ROBOT_STATE and match in resp.message
        req = _req()
        req.goal = js
        resp = service.handle(req)
        assert resp.error_code == ErrorCode.INVALID_GOAL_CONSTRAINTS and match in resp.message


def test_obstacles(run):
    seen = []
    svc = PlanService(run, on_obstacles=seen.append)
    cloud = xyz_to_pointcloud2(np.array([[1.0, 1.0, 1.0], [np.nan, 0, 0]]), "world")
    assert svc.handle(_req(obstacles=cloud)).error_code == ErrorCode.SUCCESS
    assert len(seen) == 1 and seen[0].shape == (1, 3) and svc.last_obstacles.shape == (1, 3)
    cloud.row_step = 1  # malformed
    resp = svc.handle(_req(obstacles=cloud))
    assert resp.error_code == ErrorCode.INVALID_OBSTACLES and "row_step" in resp.message
    assert svc.handle(_req()).error_code == ErrorCode.SUCCESS  # an empty cloud is "use the latest"
    assert len(seen) == 1


def _curtain() -> np.ndarray:
    """Obstacle points extending the wall up to the ceiling for y < 1.3, 2 cm apart: the only
    way over is now at y > 1.3."""
    y, z = np.meshgrid(np.arange(0.0, 1.3, 0.02), np.arange(1.3, 2.0, 0.02), indexing="ij")
    return np.stack([np.full(y.size, 1.0), y.ravel(), z.ravel()], axis=1)


def _path(resp) -> np.ndarray:
    return np.array([list(pt.positions) for pt in resp.trajectory.points])


def _valid_around(run, resp, pts) -> bool:
    live = run.robot.with_obstacles(pts, 0.02)
    return validate_path(live, live.to_unit(_path(resp))).valid


@pytest.mark.parametrize("planner", ["rrtconnect", "fallback"])
def test_plans_around_the_request_cloud(run, planner):
    pts = _curtain()
    svc = PlanService(run)
    cloud = xyz_to_pointcloud2(pts, "world")
    resp = svc.handle(_req(planner=planner, allowed_planning_time=10.0, obstacles=cloud))
    assert resp.error_code == ErrorCode.SUCCESS, resp.message
    assert "obstacle points" in resp.message
    assert _valid_around(run, resp, pts)
    q = _path(resp)
    # over the wall and round the curtain's edge: the straight way over, at y = 1, is closed now
    assert np.any(q[:, 1] > 1.3) and np.any(q[:, 2] > 1.4)
    line = np.stack([np.full(50, 1.0), np.full(50, 1.0), np.linspace(1.4, 2.0, 50)], axis=1)
    assert not validate_path(run.robot.with_obstacles(pts, 0.02), run.robot.to_unit(line)).valid
    # the request's cloud is what the service checks against: a start inside it is refused
    inside = svc.handle(_req(start=[1.0, 0.5, 1.7], planner=planner, obstacles=cloud))
    assert inside.error_code == ErrorCode.START_STATE_IN_COLLISION and "obstacle cloud" in inside.message
    assert validate_path(run.robot, run.robot.to_unit(q)).valid


def test_latest_cloud_serves_requests_without_one(run):
    pts = _curtain()
    svc = PlanService(run)
    svc.set_obstacles(pts)
    resp = svc.handle(_req(allowed_planning_time=10.0))
    assert resp.error_code == ErrorCode.SUCCESS and _valid_around(run, resp, pts)
    # start inside the cloud
    resp = svc.handle(_req(start=[1.0, 0.5, 1.7]))
    assert resp.error_code == ErrorCode.START_STATE_IN_COLLISION and "obstacle cloud" in resp.message
    resp = svc.handle(_req(goal=[1.0, 0.5, 1.7]))
    assert resp.error_code == ErrorCode.GOAL_IN_COLLISION and "obstacle cloud" in resp.message
    svc.set_obstacles(None)
    assert svc.handle(_req(start=[1.0, 0.5, 1.7])).error_code == ErrorCode.SUCCESS
    # off: clouds are ignored for planning
    off = PlanService(run, config=PlanServiceConfig(use_obstacles=False))
    off.set_obstacles(pts)
    assert off.handle(_req(start=[1.0, 0.5, 1.7])).error_code == ErrorCode.SUCCESS


def test_filtered_clouds_cover_every_original_ball(run):
    """The node hands the service voxel centres; a float32 cloud sampled at the voxel spacing
    then has rows merged and centres up to 2 voxels apart. With the accumulator's spread the
    service's balls still cover every original point's ball, so no gap opens in the curtain."""
    from scipy.spatial import cKDTree

    from ntrl_ros.conversions import CloudAccumulator

    raw = _curtain().astype(np.float32).astype(np.float64)  # what a PointCloud2 carries
    acc = CloudAccumulator(0.02)
    acc.replace(raw)
    centres = acc.points()
    gy, gz = np.meshgrid(np.linspace(0.1, 1.2, 221), np.linspace(1.4, 1.9, 101))
    plane = np.stack([np.full(gy.size, 1.0), gy.ravel(), gz.ravel()], axis=1)
    gap = plane[np.argmax(cKDTree(centres).query(plane)[0])]
    assert cKDTree(centres).query(gap)[0] > 0.02 > cKDTree(raw).query(gap)[0]  # a hole without spread
    svc = PlanService(run)
    svc.set_obstacles(centres, acc.spread)
    resp = svc.handle(_req(start=gap.tolist()))
    assert resp.error_code == ErrorCode.START_STATE_IN_COLLISION and "obstacle cloud" in resp.message
    # the request path: the service's own centroid filter adds the distance it moved points
    cloud = xyz_to_pointcloud2(raw, "world")
    resp = svc.handle(_req(start=gap.tolist(), obstacles=cloud))
    assert resp.error_code == ErrorCode.START_STATE_IN_COLLISION
    with pytest.raises(ValueError, match="spread"):
        svc.set_obstacles(centres, -1.0)


def test_cloud_outside_the_bounds_changes_nothing(run):
    svc = PlanService(run)
    far = xyz_to_pointcloud2(np.array([[5.0, 5.0, 5.0], [-1.0, 0.5, 0.5]]), "world")
    resp = svc.handle(_req(obstacles=far))
    assert resp.error_code == ErrorCode.SUCCESS and "obstacle points" not in resp.message


class FakePlanner:
    def __init__(self, fn):
        self.name = "fake"
        self.fn = fn

    def plan(self, start, goal, time_limit=None):
        return self.fn(start, goal, time_limit)


def fake_service(run, fn, **cfg):
    return PlanService(lambda name: FakePlanner(fn), robot=run.robot, config=PlanServiceConfig(**cfg),
                       planners=("fake",))


def test_planner_failures_map_to_codes(run):
    def raises(s, g, t):
        raise RuntimeError("boom")

    resp = fake_service(run, raises).handle(_req(planner="fake"))
    assert resp.error_code == ErrorCode.PLANNING_FAILED and "boom" in resp.message

    def fails(s, g, t):
        return PlanResult(False, s[None], 0.01, "fake", error="no path")

    resp = fake_service(run, fails).handle(_req(planner="fake"))
    assert resp.error_code == ErrorCode.PLANNING_FAILED and "no path" in resp.message and resp.planner == "fake"

    def through_wall(s, g, t):
        return PlanResult(True, np.stack([s, g]), 0.0, "fake")

    resp = fake_service(run, through_wall).handle(_req(planner="fake"))
    assert resp.error_code == ErrorCode.INVALID_MOTION_PLAN and "validation" in resp.message
    assert len(resp.trajectory.points) == 0

    def wrong_end(s, g, t):
        return PlanResult(True, np.stack([s, s + 0.01]), 0.0, "fake")

    resp = fake_service(run, wrong_end).handle(_req(planner="fake"))
    assert resp.error_code == ErrorCode.INVALID_MOTION_PLAN and "join" in resp.message

    def bad_shape(s, g, t):
        return PlanResult(True, np.zeros((3, 2)), 0.0, "fake")

    assert fake_service(run, bad_shape).handle(_req(planner="fake")).error_code == ErrorCode.INVALID_MOTION_PLAN


def test_timeouts(run):
    over = np.array([[0.4, 1.0, 0.5], [0.4, 1.0, 1.7], [1.6, 1.0, 1.7], [1.6, 1.0, 0.5]])

    def slow(s, g, t):
        time.sleep(0.15)
        return PlanResult(True, run.robot.to_unit(over), 0.15, "fake")

    resp = fake_service(run, slow, time_grace_s=0.0).handle(_req(planner="fake", allowed_planning_time=0.05))
    assert resp.error_code == ErrorCode.TIMED_OUT and resp.planning_time >= 0.15
    resp = fake_service(run, slow).handle(_req(planner="fake", allowed_planning_time=1.0))
    assert resp.error_code == ErrorCode.SUCCESS, resp.message
    check_trajectory(run, resp, START, GOAL, (0.5, 0.5, 0.5))

    def gives_up(s, g, t):
        return PlanResult(False, s[None], t, "fake", error="time limit exceeded")

    resp = fake_service(run, gives_up).handle(_req(planner="fake", allowed_planning_time=0.01))
    assert resp.error_code == ErrorCode.TIMED_OUT


def test_no_model_and_nonsense_requests_never_raise(run):
    svc = PlanService(None)
    resp = svc.handle(_req())
    assert resp.error_code == ErrorCode.NO_MODEL and len(resp.trajectory.points) == 0
    svc.set_source(run)
    assert svc.handle(_req()).error_code == ErrorCode.SUCCESS
    for junk in (object(), NS(start=None, goal=None, planner=3, allowed_planning_time="x"), None):
        resp = svc.handle(junk)
        assert resp.error_code < 0 and resp.message
    with pytest.raises(ValueError):
        PlanService(lambda n: None)  # a factory needs its robot


def test_learned_planner_without_field_is_no_model(run):
    from ntrl_core.run import make_planner

    svc = PlanService(lambda name: make_planner(name, run.robot, run.speed, None), robot=run.robot)
    resp = svc.handle(_req(planner="mppi"))
    assert resp.error_code == ErrorCode.NO_MODEL and "trained field" in resp.message


def test_time_parameterize():
    p = np.array([[0.0, 0.0], [1.0, 0.5], [1.0, 0.5], [1.0, 2.5]])
    t = time_parameterize(p, (0.5, 1.0))
    np.testing.assert_allclose(t, [0.0, 2.0, 2.001, 4.001])
    ta = time_parameterize(p, 1.0, max_acceleration=1.0, min_dt=0.0)
    # segment 1: d = 1 >= v^2/a = 1 -> d/v + v/a = 2; segment 3: d = 2 -> 3
    np.testing.assert_allclose(ta, [0.0, 2.0, 2.0, 5.0])
    ta = time_parameterize(np.array([[0.0], [0.25]]), 1.0, max_acceleration=1.0)
    np.testing.assert_allclose(ta, [0.0, 1.0])  # triangle: 2 sqrt(d / a)
    assert time_parameterize(np.zeros((1, 3)), 1.0).tolist() == [0.0]
    for bad in (dict(max_velocity=0.0), dict(max_velocity=1.0, max_acceleration=-1.0)):
        with pytest.raises(ValueError):
            time_parameterize(p, **bad)
    with pytest.raises(ValueError):
        time_parameterize(np.zeros((0, 2)), 1.0)


def test_acceleration_limited_service(run):
    svc = PlanService(run, config=PlanServiceConfig(max_velocity=0.5, max_acceleration=0.5))
    resp = svc.handle(_req())
    assert resp.error_code == ErrorCode.SUCCESS
    check_trajectory(run, resp, START, GOAL, (0.5, 0.5, 0.5))


def test_warm_up_plans_once_with_the_default_planner_and_never_raises(run):
    """The node warms the service up after loading a run, so that the first request does not pay
    for building the planner: warm_up plans one free pair with the default planner (cached
    afterwards), and with nothing to warm or a planner that fails it returns 0 without raising."""
    calls = []

    def records(s, g, t):
        calls.append((s, g))
        return PlanResult(True, np.stack([s, g]), 0.0, "fake")

    svc = fake_service(run, records, default_planner="fake")
    assert svc.warm_up() > 0 and len(calls) == 1
    s, g = calls[0]
    assert (run.robot.exact_clearance(np.stack([s, g])) > 1e-3).all() and not np.allclose(s, g)
    assert "fake" in svc._cache
    assert svc.warm_up(planner="nonsense") == 0.0 and len(calls) == 1

    def raises(s, g, t):
        raise RuntimeError("boom")

    assert fake_service(run, raises, default_planner="fake").warm_up() == 0.0
    assert PlanService(None).warm_up() == 0.0
    real = PlanService(run, config=PlanServiceConfig(default_planner="mppi"))
    assert real.warm_up() > 0 and "mppi" in real._cache
    assert real.handle(_req()).error_code == ErrorCode.SUCCESS
