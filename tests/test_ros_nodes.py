"""The rclpy nodes (PlannerNode, TrainerNode, main/spin) driven through tests/fake_ros.py, without ROS.

Every callback gets good and malformed input (hypothesis-made PointCloud2 messages and PlanPath
requests): no callback raises, the service always answers with an ErrorCode, bad input is logged.
The fakes live in sys.modules only while this module's fixture is active, so other test modules
still see a machine without rclpy.
"""
from __future__ import annotations

import array
import importlib
import math
import re
import shutil
import sys
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from types import SimpleNamespace as NS
from typing import Any

import fake_ros
import numpy as np
import pytest
import torch
import yaml
from fake_ros import FakeRos, call, deliver, logs, node_timers, publisher, subscription
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ntrl_core.run import PLANNERS
from ntrl_ros.bag import CLOUD, EVENTS, PARAMETERS, PATH, STATUS, read_bag, read_bag_mcap
from ntrl_ros.conversions import CloudAccumulator, pointcloud2_to_xyz, seconds, xyz_to_pointcloud2
from ntrl_ros.interfaces import MsgFactory
from ntrl_ros.planning import ErrorCode, make_request
from ntrl_ros.trainer import DONE, FAILED, TRAINING, load_node_params

ROOT = Path(__file__).resolve().parent.parent
RUN = ROOT / "pretrained" / "c3d_0"  # a trained 3D point robot: joints x, y, z in [-1, 1]
NAMES = ["x", "y", "z"]
START, GOAL = [-0.8, -0.8, 0.8], [0.8, 0.8, -0.8]  # free, and rrtconnect joins them in well under a second
NODE_MODULES = ("ntrl_ros.planner_node", "ntrl_ros.trainer_node")
CODES = set(ErrorCode.names().values())
HYPOTHESIS = dict(derandomize=True, database=None, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def serving(message: str) -> str | None:
    """The run a planner node's "serving run ... (warm-up plan N ms)" log line names, else None."""
    m = re.fullmatch(r"serving run (.+) \(warm-up plan \d+ ms\)", message)
    return m.group(1) if m else None


@dataclass
class Ros:
    fake: FakeRos
    planner_node: ModuleType
    trainer_node: ModuleType
    f: MsgFactory  # builds rclpy-backend (fake) messages

    def planner(self, **params: Any) -> Any:
        with self.fake.parameters(params):
            return self.planner_node.PlannerNode()

    def trainer(self, **params: Any) -> Any:
        with self.fake.parameters(params):
            return self.trainer_node.TrainerNode()

    def request(self, start: list[float] = START, goal: list[float] = GOAL, **kw: Any) -> Any:
        return make_request(np.asarray(start), np.asarray(goal), NAMES, **{"planner": "rrtconnect",
                            "allowed_planning_time": 5.0, **kw}, factory=self.f)

    def cloud(self, points: np.ndarray, frame: str = "world", **kw: Any) -> Any:
        return xyz_to_pointcloud2(points, frame, 1.5, factory=self.f, **kw)


@pytest.fixture(scope="module")
def ros() -> Iterator[Ros]:
    import ntrl_ros

    originals = {name: importlib.import_module(name) for name in NODE_MODULES}  # imported without ROS
    before = {name: mod.rclpy for name, mod in originals.items()}  # None here
    rclpy_before = sys.modules.get("rclpy")
    threads_before = torch.get_num_threads()  # planner nodes set their process's threads
    with pytest.MonkeyPatch.context() as mp:
        fake = fake_ros.install(mp)
        fresh = {}
        for name, mod in originals.items():  # re-import over the fakes; undo restores the originals
            mp.setattr(ntrl_ros, name.rsplit(".", 1)[1], mod)
            mp.delitem(sys.modules, name)
            fresh[name] = importlib.import_module(name)
            assert fresh[name].rclpy is fake.rclpy
        yield Ros(fake, fresh["ntrl_ros.planner_node"], fresh["ntrl_ros.trainer_node"], MsgFactory("rclpy"))
    for name, mod in originals.items():  # the rest of the suite sees what it saw before (no rclpy)
        assert sys.modules[name] is mod and mod.rclpy is before[name]
    assert sys.modules.get("rclpy") is rclpy_before
    torch.set_num_threads(threads_before)


@pytest.fixture(scope="module")
def planner(ros: Ros) -> Any:
    node = ros.planner(run_dir=str(RUN))
    assert [serving(m) for m in logs(node, "info")] == [str(RUN)]
    assert node.service.config.default_planner in node.service._cache  # warmed up: built before any request
    return node


@pytest.fixture(scope="module")
def collision_points(planner: Any) -> list[list[float]]:
    """Positions inside the joint limits that are deep inside an obstacle of c3d_0."""
    robot = planner.service.robot
    q = np.random.default_rng(0).uniform(-0.95, 0.95, (2000, 3))
    inside = q[robot.exact_clearance(robot.to_unit(q)) < -0.01]
    assert len(inside) >= 10
    return inside[:10].tolist()


def since(node: Any, n: int, level: str) -> list[str]:
    """Records logged at level after the first n records."""
    return [m for lv, m in node.get_logger().records[n:] if lv == level]


# --- hypothesis strategies ------------------------------------------------------------------------

BAD_NAMES = ["X", "", "xx", " x", "y ", "rgb", "intensity", "z\x00"]
MUTATIONS = ["rename", "drop", "duplicate", "datatype", "offset", "point_step", "row_step", "short", "no_data",
             "huge"]


def points(n_min: int = 1, n_max: int = 12, lo: float = -1.0, hi: float = 1.0) -> st.SearchStrategy:
    return st.lists(st.tuples(*[st.floats(lo, hi)] * 3), min_size=n_min, max_size=n_max).map(
        lambda p: np.array(p, dtype=np.float64).reshape(-1, 3))


@st.composite
def good_clouds(draw: st.DrawFn, ros: Ros, lo: float = -1.0, hi: float = 1.0, n_min: int = 1) -> Any:
    """Well-formed clouds: any float layout, padding, endianness, rows; sometimes NaN/inf points."""
    p = draw(points(n_min, 12, lo, hi))
    if len(p) and draw(st.booleans()):  # NaN / inf points are dropped, not an error
        bad = draw(st.lists(st.integers(0, len(p) - 1), min_size=1, max_size=len(p)))
        p[bad, draw(st.integers(0, 2))] = draw(st.sampled_from([np.nan, np.inf, -np.inf]))
    dt = draw(st.sampled_from([7, 8]))
    step = 3 * (4 if dt == 7 else 8) + draw(st.integers(0, 5))
    rows = draw(st.sampled_from([h for h in (1, 2, 3) if len(p) % h == 0]))
    return ros.cloud(p, datatype=dt, point_step=step, big_endian=draw(st.booleans()), height=rows)


@st.composite
def malformed_clouds(draw: st.DrawFn, ros: Ros) -> Any:
    """A non-empty well-formed cloud with one defect that makes it unreadable (never an empty cloud)."""
    msg = draw(good_clouds(ros))
    fields = list(msg.fields)
    i = draw(st.sampled_from([k for k, f in enumerate(fields) if f.name in "xyz"]))
    size = {7: 4, 8: 8}[fields[i].datatype]
    kind = draw(st.sampled_from(MUTATIONS))
    PointField = ros.fake.msg("sensor_msgs/msg/PointField")
    if kind == "rename":
        fields[i].name = draw(st.sampled_from(BAD_NAMES))
    elif kind == "drop":
        del fields[i]
    elif kind == "duplicate":
        fields.append(PointField(name=fields[i].name, offset=0, datatype=7, count=1))
    elif kind == "datatype":
        fields[i].datatype = draw(st.integers(0, 255).filter(lambda d: d not in (7, 8)))
    elif kind == "offset":
        fields[i].offset = draw(st.integers(max(0, msg.point_step - size + 1), 2**32 - 1))
    elif kind == "point_step":  # smaller than the fields need
        msg.point_step = draw(st.integers(0, max(f.offset + {7: 4, 8: 8}[f.datatype] for f in fields) - 1))
    elif kind == "row_step":
        msg.row_step = draw(st.integers(0, msg.width * msg.point_step - 1))
    elif kind == "short":
        msg.data = msg.data[: draw(st.integers(0, len(msg.data) - 1))]
    elif kind == "no_data":
        msg.data = array.array("B")
    else:  # huge: claims 2^32 - 1 points in a few bytes
        msg.height, msg.width = 1, 2**32 - 1
    msg.fields = fields
    return msg


@st.composite
def random_clouds(draw: st.DrawFn, ros: Ros) -> Any:
    """Arbitrary field lists, sizes and bytes: mostly malformed, sometimes not."""
    PointField = ros.fake.msg("sensor_msgs/msg/PointField")
    fields = draw(st.lists(st.builds(PointField, name=st.sampled_from(["x", "y", "z"] + BAD_NAMES),
                                     offset=st.integers(0, 40), datatype=st.one_of(st.sampled_from([7, 8]),
                                                                                   st.integers(0, 255)),
                                     count=st.integers(0, 3)), max_size=6))
    return ros.fake.msg("sensor_msgs/msg/PointCloud2")(
        height=draw(st.integers(0, 3)), width=draw(st.integers(0, 4)), fields=fields,
        is_bigendian=draw(st.booleans()), point_step=draw(st.integers(0, 40)), row_step=draw(st.integers(0, 200)),
        data=draw(st.binary(max_size=600)), is_dense=draw(st.booleans()))


@st.composite
def any_cloud(draw: st.DrawFn, ros: Ros, lo: float = -1.0, hi: float = 1.0) -> tuple[Any, bool | None]:
    """(cloud, malformed?); None = decide by reading it (random clouds)."""
    kind = draw(st.sampled_from(["good", "malformed", "malformed", "random", "empty"]))
    if kind == "good":
        return draw(good_clouds(ros, lo, hi)), False
    if kind == "malformed":
        return draw(malformed_clouds(ros)), True
    if kind == "empty":  # height * width == 0 whatever the rest says: an empty cloud, not an error
        msg = draw(random_clouds(ros))
        msg.height, msg.width = draw(st.sampled_from([(0, 0), (0, 7), (5, 0)]))
        return msg, False
    return draw(random_clouds(ros)), None


def unreadable(fn: Callable[[], Any]) -> bool:
    try:
        fn()
    except ValueError:
        return True
    return False


# --- PlannerNode: the service -----------------------------------------------------------------------


def check_success(ros: Ros, resp: Any) -> None:
    assert isinstance(resp, ros.fake.msg("ntrl_msgs/srv/PlanPath").Response)
    assert resp.error_code == ErrorCode.SUCCESS, resp.message
    tr = resp.trajectory
    assert list(tr.joint_names) == NAMES and tr.header.frame_id == "world"
    q = np.array([list(p.positions) for p in tr.points])
    t = np.array([seconds(p.time_from_start) for p in tr.points])
    assert len(q) >= 2 and t[0] == 0 and np.all(np.diff(t) > 0)
    np.testing.assert_allclose(q[0], START, atol=1e-12)
    np.testing.assert_allclose(q[-1], GOAL, atol=1e-12)
    assert resp.planner == "rrtconnect" and resp.planning_time > 0 and resp.message.startswith("ok")


def test_valid_request_answers_success_and_publishes_event_and_path(ros: Ros, planner: Any) -> None:
    events, paths = publisher(planner, "~/plan_events"), publisher(planner, "~/path")
    n_ev, n_path, n_log = len(events.messages), len(paths.messages), len(planner.get_logger().records)
    req = ros.request()
    resp = call(planner, "~/plan", req)
    check_success(ros, resp)
    assert len(events.messages) == n_ev + 1 and len(paths.messages) == n_path + 1
    ev, path = events.messages[-1], paths.messages[-1]
    assert isinstance(ev, ros.fake.msg("ntrl_msgs/msg/PlanEvent"))
    assert ev.error_code == ErrorCode.SUCCESS and ev.requested_planner == "rrtconnect" and ev.latency > 0
    assert ev.trajectory == resp.trajectory and list(ev.start.name) == NAMES and ev.obstacle_points == 0
    assert isinstance(path, ros.fake.msg("nav_msgs/msg/Path")) and path.header.frame_id == "world"
    xyz = [[p.pose.position.x, p.pose.position.y, p.pose.position.z] for p in path.poses]
    np.testing.assert_allclose(xyz, [list(p.positions) for p in resp.trajectory.points])
    assert all(p.pose.orientation.w == 1.0 for p in path.poses)
    assert [m for m in since(planner, n_log, "info") if m.startswith("plan rrtconnect: code 1 in")]
    assert since(planner, n_log, "warning") == []


def test_joint_order_obstacle_cloud_and_default_time(ros: Ros, planner: Any) -> None:
    f = ros.f
    req = ros.request(allowed_planning_time=0.0)  # 0 = the node's default
    order = [2, 0, 1]
    req.start = f.new("sensor_msgs/msg/JointState", name=[NAMES[i] for i in order],
                      position=f.float64s(np.asarray(START)[order]))
    req.obstacles = ros.cloud(np.array([[0.9, -0.9, 0.9], [np.nan, 0.0, 0.0]]))  # a valid cloud (NaN dropped)
    check_success(ros, call(planner, "~/plan", req))
    assert publisher(planner, "~/plan_events").messages[-1].obstacle_points == 2
    assert planner.service.last_obstacles.shape == (1, 3)


def test_node_with_bag_writes_a_readable_bag(ros: Ros, tmp_path: Path) -> None:
    node = ros.planner(run_dir=str(RUN), bag_dir=str(tmp_path), bag_split_s=0.0, watch_run_s=0.0)
    assert [t.period for t in node_timers(node)] == [1.0]  # the bag's poll; watch_run_s 0 = no reload timer
    ok = call(node, "~/plan", ros.request())
    bad = call(node, "~/plan", ros.request(planner="astar"))
    assert (ok.error_code, bad.error_code) == (ErrorCode.SUCCESS, ErrorCode.UNKNOWN_PLANNER)
    node_timers(node)[0].fire()
    node.destroy_node()
    assert node.bag.closed
    (bag,) = tmp_path.iterdir()
    assert bag.name.startswith("ntrl_planner_")
    for reader in (read_bag, read_bag_mcap):
        msgs = by_topic(reader(bag))
        assert {k: len(v) for k, v in msgs.items()} == {PARAMETERS: 1, EVENTS: 2, PATH: 1}, reader
        params = yaml.safe_load(msgs[PARAMETERS][0].data)
        assert params["run_dir"] == str(RUN) and params["max_velocity"] == [0.5]
        ev_ok, ev_bad = msgs[EVENTS]
        assert [ev_ok.error_code, ev_bad.error_code] == [ErrorCode.SUCCESS, ErrorCode.UNKNOWN_PLANNER]
        assert len(ev_ok.trajectory.points) == len(ok.trajectory.points) == len(msgs[PATH][0].poses)
        assert ev_bad.message == bad.message and "astar" in bad.message
    (warning,) = logs(node, "warning")
    assert warning.startswith("plan astar: code -101")


def by_topic(msgs: list[tuple[str, int, Any]]) -> dict[str, list[Any]]:
    out: dict[str, list[Any]] = {}
    for topic, _, m in msgs:
        out.setdefault(topic, []).append(m)
    return out


@pytest.mark.parametrize("exe", ["planner", "trainer"])
def test_two_nodes_started_in_the_same_second_log_to_two_bags(ros: Ros, tmp_path: Path, exe: str) -> None:
    make = getattr(ros, exe)  # (a respawn, or a second instance sharing bag_dir)
    nodes = [make(bag_dir=str(tmp_path / "bags"), out_dir=str(tmp_path)) for _ in range(3)]  # the planner: no run
    assert len({n.bag.path for n in nodes}) == 3
    assert all(n.bag.path.name.startswith(f"ntrl_{exe}_") for n in nodes)
    for n in nodes:
        n.destroy_node()
        assert read_bag(n.bag.path)[0][0] == PARAMETERS


@st.composite
def joint_states(draw: st.DrawFn, ros: Ros, q: list[float], defect: str | None, collide: list[list[float]]) -> Any:
    """A JointState of positions q (in a random joint order) with one defect, or none."""
    names, pos = list(NAMES), [float(v) for v in q]
    if defect == "bounds":
        pos[draw(st.integers(0, 2))] = draw(st.sampled_from([-1.0, 1.0])) * draw(st.floats(1.001, 1e300))
    elif defect == "collision":
        pos = list(draw(st.sampled_from(collide)))
    perm = draw(st.permutations(range(3)))
    names, pos = [names[i] for i in perm], [pos[i] for i in perm]
    k, j = draw(st.permutations(range(3)))[:2]
    unknown = st.text(max_size=4).filter(lambda s: s not in NAMES)
    if defect == "missing":
        del names[k], pos[k]
    elif defect == "duplicate":
        names[k] = names[j]
    elif defect == "unknown":
        names.append(draw(unknown))
        pos.append(draw(st.floats(-1, 1)))
    elif defect == "renamed":
        names[k] = draw(unknown)
    elif defect == "size":
        pos = pos + [0.0] if draw(st.booleans()) else pos[:-1]
    elif defect == "nonfinite":
        pos[k] = draw(st.sampled_from([math.nan, math.inf, -math.inf]))
    elif defect == "empty":
        names, pos = [], []
    return ros.f.new("sensor_msgs/msg/JointState", name=names, position=ros.f.float64s(pos))


FORMAT_DEFECTS = ["missing", "duplicate", "unknown", "renamed", "size", "nonfinite", "empty"]


# the request checks in the order PlanService makes them: (slot, defect class, code)
CHECKS = [("planner", "", ErrorCode.UNKNOWN_PLANNER), ("time", "", ErrorCode.INVALID_REQUEST),
          ("start", "format", ErrorCode.INVALID_ROBOT_STATE), ("goal", "format", ErrorCode.INVALID_GOAL_CONSTRAINTS),
          ("start", "bounds", ErrorCode.START_STATE_INVALID), ("goal", "bounds", ErrorCode.GOAL_STATE_INVALID),
          ("start", "collision", ErrorCode.START_STATE_IN_COLLISION),
          ("goal", "collision", ErrorCode.GOAL_IN_COLLISION), ("obstacles", "", ErrorCode.INVALID_OBSTACLES)]


@st.composite
def bad_requests(draw: st.DrawFn, ros: Ros, collide: list[list[float]], first: int) -> tuple[Any, int]:
    """(a request failing CHECKS[first], maybe with more defects only later checks would catch; its code)."""
    chosen = {CHECKS[first][0]: CHECKS[first][1]}
    for slot, cls, _ in CHECKS[first + 1:]:
        if slot not in chosen and draw(st.booleans()):
            chosen[slot] = cls
    planner, limit, obstacles = "rrtconnect", 5.0, None
    if "planner" in chosen:
        planner = draw(st.text(max_size=10).filter(lambda s: s.strip() and s.strip() not in PLANNERS))
    if "time" in chosen:
        limit = draw(st.one_of(st.floats(max_value=-1e-300), st.sampled_from([math.nan, math.inf, -math.inf])))
    if "obstacles" in chosen:
        obstacles = draw(malformed_clouds(ros))
    states = {}
    for which, q in (("start", START), ("goal", GOAL)):
        defect = chosen.get(which)
        if defect == "format":
            defect = draw(st.sampled_from(FORMAT_DEFECTS))
        states[which] = draw(joint_states(ros, q, defect, collide))
    req = ros.request(planner=planner, allowed_planning_time=limit, obstacles=obstacles)
    req.start, req.goal = states["start"], states["goal"]
    return req, CHECKS[first][2]


@pytest.mark.parametrize("first", range(len(CHECKS)), ids=[f"{s}-{c}".strip("-") for s, c, _ in CHECKS])
def test_malformed_requests_get_their_error_code_and_the_node_keeps_serving(
        ros: Ros, planner: Any, collision_points: list[list[float]], first: int) -> None:
    events, paths = publisher(planner, "~/plan_events"), publisher(planner, "~/path")
    code = CHECKS[first][2]
    assert code in CODES and code != ErrorCode.SUCCESS

    @settings(max_examples=6, **HYPOTHESIS)
    @given(bad_requests(ros, collision_points, first))
    def check(case: tuple[Any, int]) -> None:
        req, expected = case
        n_ev, n_path, n_log = len(events.messages), len(paths.messages), len(planner.get_logger().records)
        resp = call(planner, "~/plan", req)
        assert resp.error_code == expected == code, resp.message
        assert resp.message and len(resp.trajectory.points) == 0 and list(resp.trajectory.joint_names) == NAMES
        (warning,) = since(planner, n_log, "warning")
        assert f": code {code} in " in warning and resp.message in warning
        assert len(events.messages) == n_ev + 1 and events.messages[-1].error_code == code
        assert len(paths.messages) == n_path  # no path for a failure

    check()
    check_success(ros, call(planner, "~/plan", ros.request()))  # still serving


@pytest.mark.parametrize("junk", [None, NS(), NS(start=None, goal=None, planner=3, allowed_planning_time="x"),
                                  NS(start=NS(name=["x"]), goal=7, planner="rrtconnect", allowed_planning_time=1.0)])
def test_duck_typed_junk_never_raises(ros: Ros, planner: Any, junk: Any) -> None:
    # rclpy only ever hands over real requests; the callback is robust to anything all the same
    n_log = len(planner.get_logger().records)
    resp = planner._on_plan(junk, ros.fake.msg("ntrl_msgs/srv/PlanPath").Response())
    assert resp.error_code in CODES and resp.error_code < 0 and resp.message
    assert since(planner, n_log, "warning")


def test_cloud_overflowing_obstacle_points_still_answers(ros: Ros, planner: Any) -> None:
    req = ros.request()
    req.obstacles = ros.cloud(np.ones((4, 3)) * 0.5)
    req.obstacles.height = req.obstacles.width = 2**32 - 1  # 2^64 points claimed in 48 bytes
    n_log = len(planner.get_logger().records)
    resp = call(planner, "~/plan", req)
    assert resp.error_code == ErrorCode.INVALID_OBSTACLES and "row_step" in resp.message
    # the answer is logged; the PlanEvent is not (its obstacle_points is a uint32, width * height is not)
    assert since(planner, n_log, "warning")[0].startswith("plan rrtconnect: code -102 in ")


# --- PlannerNode without a (usable) run ---------------------------------------------------------------


def no_model(ros: Ros, node: Any) -> None:
    n_log = len(node.get_logger().records)
    resp = call(node, "~/plan", ros.request())
    assert resp.error_code == ErrorCode.NO_MODEL and "no trained run" in resp.message
    assert len(resp.trajectory.points) == 0
    assert publisher(node, "~/plan_events").messages[-1].error_code == ErrorCode.NO_MODEL
    assert any("code -100" in m for m in since(node, n_log, "warning"))


def test_no_run_dir_answers_no_model(ros: Ros) -> None:
    node = ros.planner()
    assert logs(node, "warning") == ["no run_dir parameter: every request will get NO_MODEL"]
    assert node_timers(node) == []  # nothing to watch
    no_model(ros, node)
    node.destroy_node()


def test_threads_parameter_sets_the_process_torch_threads(ros: Ros) -> None:
    torch.set_num_threads(2)
    ros.planner(threads=0).destroy_node()  # 0: torch's default stays
    assert torch.get_num_threads() == 2
    ros.planner().destroy_node()  # the default: one thread (config/planner.yaml says why)
    assert torch.get_num_threads() == 1


def test_missing_run_dir_answers_no_model_until_the_run_appears(ros: Ros, tmp_path: Path) -> None:
    run_dir = tmp_path / "runs" / "latest"
    node = ros.planner(run_dir=str(run_dir), watch_run_s=0.5)
    assert logs(node, "warning") == [f"no run at {run_dir} yet: NO_MODEL until one appears"]
    (watch,) = node_timers(node)
    assert watch.period == 0.5
    no_model(ros, node)
    watch.fire()  # still nothing there
    no_model(ros, node)
    shutil.copytree(RUN, run_dir)
    watch.fire()
    assert serving(logs(node, "info")[-1]) == str(run_dir)
    check_success(ros, call(node, "~/plan", ros.request()))
    node.destroy_node()


def test_corrupt_run_is_logged_and_a_good_one_is_picked_up(ros: Ros, tmp_path: Path) -> None:
    bad = tmp_path / "run_000"
    shutil.copytree(RUN, bad)
    (bad / "checkpoint.pt").write_bytes(b"\x00garbage, not a torch file" * 10)
    latest = tmp_path / "latest"
    latest.symlink_to(bad.name)
    node = ros.planner(run_dir=str(latest))
    (err,) = logs(node, "error")
    assert err.startswith(f"cannot load run {bad}") and "corrupt" in err
    no_model(ros, node)
    node._check_run()  # a broken run is not retried every tick
    assert len(logs(node, "error")) == 1
    good = tmp_path / "run_001"
    shutil.copytree(RUN, good)
    tmp = tmp_path / "latest.tmp"
    tmp.symlink_to(good.name)
    tmp.replace(latest)  # as the trainer re-points latest
    node_timers(node)[0].fire()
    assert serving(logs(node, "info")[-1]) == str(good)
    check_success(ros, call(node, "~/plan", ros.request()))
    node.destroy_node()


# --- PlannerNode and TrainerNode: clouds ------------------------------------------------------------


def test_planner_cloud_callback_never_raises(ros: Ros) -> None:
    node = ros.planner()  # the callback needs no run; the module's planner keeps an obstacle-free scene
    seen = {True: 0, False: 0}

    @settings(max_examples=60, **HYPOTHESIS)
    @given(any_cloud(ros, -2.0, 2.0))
    def check(case: tuple[Any, bool | None]) -> None:
        msg, bad = case
        oracle = unreadable(lambda: CloudAccumulator(0.02).replace(pointcloud2_to_xyz(msg)))
        if bad is not None:
            assert oracle == bad  # the strategies make what they claim
        n_log = len(node.get_logger().records)
        deliver(node, "obstacles", msg)
        warnings = since(node, n_log, "warning")
        assert len(warnings) == int(oracle) and all(w.startswith("bad obstacle cloud: ") for w in warnings)
        seen[oracle] += 1

    check()
    assert min(seen.values()) >= 10, seen
    n_log = len(node.get_logger().records)
    far = ros.cloud(np.array([[1e9, 0.0, 0.0]]))  # finite, but beyond what voxel keys can index
    deliver(node, "obstacles", far)
    assert since(node, n_log, "warning")[0].startswith("bad obstacle cloud: points are too far")
    deliver(node, "obstacles", ros.cloud(np.zeros((0, 3))))  # an empty scene is a change too
    cube = ros.cloud(np.random.default_rng(0).uniform(-0.5, 0.5, (500, 3)))
    deliver(node, "obstacles", cube)
    assert since(node, n_log, "info")[-1].startswith("scene changed: ")
    pts, spread = node.service._latest  # voxel centres, and how far they are from the points
    assert len(pts) == len(node.cloud) and spread == node.cloud.spread > 0
    n_log = len(node.get_logger().records)
    deliver(node, "obstacles", cube)  # the same scene again: no change
    assert since(node, n_log, "info") == []
    node.destroy_node()


def test_requests_plan_around_the_latest_obstacle_cloud(ros: Ros) -> None:
    node = ros.planner(run_dir=str(RUN))
    rng = np.random.default_rng(0)
    deliver(node, "obstacles", ros.cloud(np.asarray(START) + rng.normal(0, 0.03, (200, 3))))  # a blob on START
    resp = call(node, "~/plan", ros.request())
    assert resp.error_code == ErrorCode.START_STATE_IN_COLLISION and "obstacle cloud" in resp.message
    deliver(node, "obstacles", ros.cloud(np.zeros((0, 3))))  # the blob went away
    check_success(ros, call(node, "~/plan", ros.request()))
    # a wall of points on voxel centres (voxel 0.02: the filters keep them as they are), in the plane
    # x = 0.01 from z = -0.19 up: balls of radius 0.02, 0.02 apart, close it down to z = -0.207
    yz = np.stack(np.meshgrid(-0.99 + 0.02 * np.arange(100), -0.19 + 0.02 * np.arange(60), indexing="ij"), -1)
    deliver(node, "obstacles", ros.cloud(np.c_[np.full(100 * 60, 0.01), yz.reshape(-1, 2)]))
    resp = call(node, "~/plan", ros.request())
    check_success(ros, resp)
    q = np.array([list(p.positions) for p in resp.trajectory.points])
    i = int(np.flatnonzero((q[:-1, 0] < 0.01) & (q[1:, 0] >= 0.01))[0])  # the segment through the wall's plane
    z = q[i, 2] + (q[i + 1, 2] - q[i, 2]) * (0.01 - q[i, 0]) / (q[i + 1, 0] - q[i, 0])
    assert z < -0.2  # under the wall
    assert sum(m.startswith("scene changed: ") for m in logs(node, "info")) == 3  # three clouds, three changes
    (warning,) = logs(node, "warning")
    assert warning.startswith("plan rrtconnect: code -10 ")
    node.destroy_node()


class FakeTraining:
    """Stands in for TrainerLogic.train_run: waits for release, then 'finishes' (or fails)."""

    def __init__(self, out: Path, wait: bool = True) -> None:
        self.out = out
        self.release = threading.Event()
        if not wait:
            self.release.set()
        self.fail = False
        self.trained: list[np.ndarray] = []

    def __call__(self, pts: np.ndarray) -> Path:
        assert self.release.wait(10)
        if self.fail:
            raise RuntimeError("out of memory (fake)")
        self.trained.append(pts)
        return self.out / f"run_{len(self.trained):03d}"


def box(center: tuple[float, float, float], size: float = 0.3, n: int = 3000, seed: int = 0) -> np.ndarray:
    """(n, 3) points on the surface of a cube."""
    rng = np.random.default_rng(seed)
    u = rng.uniform(-1, 1, (n, 3))
    u[np.arange(n), rng.integers(0, 3, n)] = np.sign(rng.uniform(-1, 1, n))
    return np.asarray(center) + 0.5 * size * u


SMALL = dict(lower=[0.0, 0.0, 0.0], upper=[1.0, 1.0, 1.0], voxel=0.1, min_points=5, epochs=3, status_rate=2.0)


def trainer(ros: Ros, tmp_path: Path, wait: bool = True, **params: Any) -> tuple[Any, FakeTraining]:
    node = ros.trainer(**{**SMALL, "out_dir": str(tmp_path / "runs"), **params})
    fake = node.logic.train_run = FakeTraining(tmp_path / "runs", wait)
    return node, fake


def test_trainer_cloud_callback_never_raises(ros: Ros, tmp_path_factory: pytest.TempPathFactory) -> None:
    node, fake = trainer(ros, tmp_path_factory.mktemp("trainer"), wait=False, min_points=1)
    seen = {True: 0, False: 0}

    @settings(max_examples=60, **HYPOTHESIS)
    @given(any_cloud(ros, -0.5, 1.5))
    def check(case: tuple[Any, bool | None]) -> None:
        msg, bad = case
        oracle = unreadable(lambda: pointcloud2_to_xyz(msg))
        if bad is not None:
            assert oracle == bad
        n_log = len(node.get_logger().records)
        deliver(node, "points", msg)
        warnings = since(node, n_log, "warning")
        assert len(warnings) == int(oracle) and all(w.startswith("bad cloud: ") for w in warnings)
        seen[oracle] += 1

    check()
    assert min(seen.values()) >= 10, seen
    assert node.logic.wait(10) and node.logic.trainings >= 1 and len(fake.trained) >= 1
    node.destroy_node()


def test_trainer_trains_on_scene_changes_and_publishes_status(ros: Ros, tmp_path: Path) -> None:
    node, fake = trainer(ros, tmp_path)
    sub = subscription(node, "points")
    assert sub.qos == ros.fake.rclpy.qos.qos_profile_sensor_data
    (tick,) = node_timers(node)
    assert tick.period == 0.5
    status = publisher(node, "training_status")
    TrainingStatus = ros.fake.msg("ntrl_msgs/msg/TrainingStatus")

    deliver(node, "points", ros.cloud(np.zeros((0, 3))))  # an empty view: nothing to train on
    tick.fire()
    assert node.logic.trainings == 0 and status.messages[-1].state == TrainingStatus.IDLE
    deliver(node, "points", ros.cloud(box((0.5, 0.5, 0.4))))
    assert node.logic.trainings == 1
    assert logs(node, "info")[-1].startswith("scene changed (") and logs(node, "info")[-1].endswith("): training")
    tick.fire()
    tick.fire()
    assert [m.state for m in status.messages[-2:]] == [TRAINING, TRAINING] and status.messages[-1].epochs == 3
    assert isinstance(status.messages[-1], TrainingStatus)
    assert sum(m.startswith("training TRAINING") for m in logs(node, "info")) == 1  # logged on changes only
    deliver(node, "points", ros.cloud(box((0.5, 0.5, 0.4), seed=1)))  # the same box resampled
    assert node.logic.trainings == 1
    fake.release.set()
    assert node.logic.wait(10)
    tick.fire()
    done = status.messages[-1]
    assert done.state == DONE and done.checkpoint_path.endswith("run_001/checkpoint.pt")
    assert logs(node, "info")[-1].startswith("training DONE: trained run_001")
    fake.fail = True
    deliver(node, "points", ros.cloud(box((0.25, 0.75, 0.4))))  # the box moved: retrain
    assert node.logic.wait(10) and node.logic.trainings == 2
    tick.fire()
    assert status.messages[-1].state == FAILED and "out of memory" in status.messages[-1].message
    assert logs(node, "error")[-1].startswith("training FAILED: training failed: RuntimeError")
    assert logs(node, "warning") == []
    node.destroy_node()


def test_trainer_frames_transform_and_reliable_qos(ros: Ros, tmp_path: Path) -> None:
    node, _ = trainer(ros, tmp_path, wait=False, cloud_topic="camera/points", qos="reliable", qos_depth=7)
    assert subscription(node, "camera/points").qos == ros.fake.rclpy.qos.QoSProfile(
        depth=7, reliability=ros.fake.rclpy.qos.ReliabilityPolicy.RELIABLE)
    for _ in range(2):
        deliver(node, "camera/points", ros.cloud(box((0.5, 0.5, 0.4)), frame="camera"))
    (warning,) = logs(node, "warning")  # once per frame, not per cloud
    assert "cloud in frame 'camera'" in warning and "'world'" in warning
    node.destroy_node()
    moved, _ = trainer(ros, tmp_path, wait=False, cloud_translation=[0.2, 0.0, 0.0])
    deliver(moved, "points", ros.cloud(box((0.3, 0.5, 0.4)), frame="camera"))
    assert logs(moved, "warning") == []  # a transform is set: the frame is taken to be the camera's
    np.testing.assert_allclose(moved.logic.cloud.points().mean(axis=0), [0.5, 0.5, 0.4], atol=0.05)
    assert moved.logic.wait(10) and node.logic.wait(10)
    moved.destroy_node()


def test_trainer_bad_parameters_raise_at_start_up(ros: Ros, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="qos must be 'sensor_data' or 'reliable', got 'best_effort'"):
        ros.trainer(**SMALL, out_dir=str(tmp_path), qos="best_effort")
    with pytest.raises(ValueError, match="workspace bounds"):
        ros.trainer(**{**SMALL, "upper": [1.0, 0.0, 1.0]}, out_dir=str(tmp_path))
    with pytest.raises(fake_ros.InvalidParameterTypeException, match="epochs"):  # as rclpy: 3.0 is not an int
        ros.trainer(**{**SMALL, "epochs": 3.0}, out_dir=str(tmp_path))
    with pytest.raises(fake_ros.InvalidParameterTypeException, match="default_planning_time"):
        ros.planner(default_planning_time=5)


def test_trainer_bag_is_closed_by_destroy_node(ros: Ros, tmp_path: Path) -> None:
    node, fake = trainer(ros, tmp_path, wait=False, bag_dir=str(tmp_path / "bags"), bag_cloud_every=2,
                         bag_split_s=0.0)
    clouds = [box((0.5, 0.5, 0.4), n=200, seed=i) for i in range(3)]
    for c in clouds:
        deliver(node, "points", ros.cloud(c))
    assert node.logic.wait(10)
    tick = node_timers(node)[0]
    tick.fire()
    tick.fire()
    node.destroy_node()
    assert node.bag.closed
    raw = read_bag(node.bag.path)
    msgs = by_topic(raw)
    assert {k: len(v) for k, v in msgs.items()} == {PARAMETERS: 1, CLOUD: 2, STATUS: 2}
    assert [m.state for m in msgs[STATUS]] == [DONE, DONE]
    params = yaml.safe_load(msgs[PARAMETERS][0].data)
    assert params["upper"] == [1.0, 1.0, 1.0] and params["bag_cloud_every"] == 2
    assert len(msgs[CLOUD]) == len(clouds[::2])
    for got, want in zip(msgs[CLOUD], clouds[::2]):  # every 2nd cloud, float32 on the wire
        np.testing.assert_allclose(pointcloud2_to_xyz(got), want, atol=1e-6)
    assert [t for topic, t, _ in raw if topic == CLOUD] == [1_500_000_000] * 2  # stamped by the header


def test_shipped_parameter_files_start_both_nodes(ros: Ros, tmp_path: Path) -> None:
    params = load_node_params(ROOT / "config" / "trainer.yaml", "ntrl_trainer")
    node = ros.trainer(**{**params, "out_dir": str(tmp_path / "runs")})
    assert node.params["upper"] == [2.0, 2.0, 2.0] and node.logic.config.epochs == params["epochs"]
    assert subscription(node, params["cloud_topic"]).qos == ros.fake.rclpy.qos.qos_profile_sensor_data
    node.destroy_node()
    params = load_node_params(ROOT / "config" / "planner.yaml", "ntrl_planner")
    node = ros.planner(**{**params, "run_dir": str(RUN)})
    assert node.service.config.default_planner == params["default_planner"]
    check_success(ros, call(node, "~/plan", ros.request()))
    node.destroy_node()


# --- main() / spin() ------------------------------------------------------------------------------


@pytest.mark.parametrize("exe", ["planner", "trainer"])
def test_main_spins_until_ctrl_c_then_destroys_and_shuts_down(ros: Ros, tmp_path: Path, exe: str) -> None:
    mod = ros.planner_node if exe == "planner" else ros.trainer_node
    ros.fake.calls.clear()
    with ros.fake.parameters({"out_dir": str(tmp_path), "bag_dir": str(tmp_path / "bags")}):
        mod.main(["--ros-args", "-p", "x:=1"])  # KeyboardInterrupt from spin ends it quietly
    (init, (spin, node), shut) = ros.fake.calls
    assert init == ("init", ["--ros-args", "-p", "x:=1"]) and spin == "spin" and shut == ("try_shutdown",)
    assert type(node).__name__ == ("PlannerNode" if exe == "planner" else "TrainerNode")
    assert node._fake_destroyed and node.bag.closed
    assert read_bag(node.bag.path)[0][0] == PARAMETERS


def test_spin_destroys_and_shuts_down_when_spin_fails_or_returns(ros: Ros) -> None:
    from ntrl_ros.spin import spin

    made: list[Any] = []

    def make() -> Any:
        made.append(ros.planner())
        return made[-1]

    ros.fake.calls.clear()
    ros.fake.spin_raises = RuntimeError("executor died")
    try:
        with pytest.raises(RuntimeError, match="executor died"):
            spin("planner", ros.fake.rclpy, make, None)
        ros.fake.spin_raises = None
        spin("planner", ros.fake.rclpy, make, [])
    finally:
        ros.fake.spin_raises = KeyboardInterrupt
    assert [c[0] for c in ros.fake.calls] == ["init", "spin", "try_shutdown"] * 2
    assert len(made) == 2 and all(n._fake_destroyed for n in made)
    assert not ros.fake.rclpy.ok()


# --- the harness is as strict as rclpy ----------------------------------------------------------------


def test_fake_messages_behave_like_rclpy_generated_classes(ros: Ros) -> None:
    JointState = ros.fake.msg("sensor_msgs/msg/JointState")
    PointCloud2 = ros.fake.msg("sensor_msgs/msg/PointCloud2")
    js = JointState(name=["x"], position=np.array([1.0]))  # the constructor copies into array.array
    assert js.position == array.array("d", [1.0]) and js.header.frame_id == "" and js.velocity == array.array("d")
    for bad in (lambda: setattr(js, "position", np.zeros(2)), lambda: setattr(js, "name", "xyz"),
                lambda: setattr(js.header.stamp, "sec", np.int64(1)), lambda: setattr(js.header.stamp, "sec", 2**31),
                lambda: setattr(js, "header", ros.fake.msg("std_msgs/msg/String")()),
                lambda: JointState(nmae=["x"])):
        with pytest.raises(AssertionError):
            bad()
    with pytest.raises(AttributeError):
        js.colour = 1
    assert ros.fake.msg("geometry_msgs/msg/Quaternion")().w == 1.0
    assert ros.fake.msg("ntrl_msgs/srv/PlanPath").Response.NO_MODEL == ErrorCode.NO_MODEL
    cloud = ros.cloud(np.arange(12.0).reshape(4, 3))
    assert isinstance(cloud, PointCloud2) and isinstance(cloud.data, array.array)
    back = ros.fake.rclpy.serialization.deserialize_message(ros.fake.rclpy.serialization.serialize_message(cloud),
                                                            PointCloud2)
    assert back == cloud and back is not cloud
    np.testing.assert_array_equal(pointcloud2_to_xyz(back), np.arange(12.0).reshape(4, 3))
    with pytest.raises(TypeError):
        publisher(ros.planner(), "~/path").publish(cloud)  # rclpy refuses a message of another type
