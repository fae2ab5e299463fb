"""ntrl_msgs definitions (msg_defs/) registered with rosbags: code and definitions cannot drift."""
import ast
import dataclasses
import re
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

from ntrl_ros import interfaces as I
from ntrl_ros.conversions import joint_state_msg, time_msg, xyz_to_pointcloud2
from ntrl_ros.planning import EVENT_TYPE, RESPONSE_TYPE, ErrorCode, PlanService

ROOT = Path(__file__).resolve().parents[1]
NTRL_TYPES = ["ntrl_msgs/msg/PlanEvent", "ntrl_msgs/msg/TrainingStatus",
              "ntrl_msgs/srv/PlanPath_Request", "ntrl_msgs/srv/PlanPath_Response"]


def test_definitions_found_in_the_checkout_and_all_types_registered():
    assert I.definitions_dir() == ROOT / "msg_defs"
    store = I.typestore()
    assert store is I.typestore()  # cached
    for t in NTRL_TYPES:
        assert t in store.types
        assert I.msg_class(t).__msgtype__ == t


def test_env_override_and_missing_definitions(tmp_path, monkeypatch):
    monkeypatch.setenv("NTRL_MSGS_DIR", str(ROOT / "msg_defs"))
    assert I.definitions_dir() == ROOT / "msg_defs"
    monkeypatch.setattr(I, "_candidate_dirs", lambda: [tmp_path])
    with pytest.raises(I.InterfaceError, match="not found"):
        I.definitions_dir()


def test_split_srv():
    req, resp = I.split_srv("int32 a\n---\nint32 b\n")
    assert req.strip() == "int32 a" and resp.strip() == "int32 b"
    for bad in ("int32 a\n", "int32 a\n---\n---\nint32 b\n"):
        with pytest.raises(I.InterfaceError):
            I.split_srv(bad)


def test_error_codes_match_the_srv_exactly():
    assert ErrorCode.names() == I.constants(RESPONSE_TYPE)
    # MoveItErrorCodes numbers for the names MoveIt has
    moveit = {"SUCCESS": 1, "PLANNING_FAILED": -1, "INVALID_MOTION_PLAN": -2, "TIMED_OUT": -6,
              "START_STATE_IN_COLLISION": -10, "GOAL_IN_COLLISION": -12, "INVALID_GOAL_CONSTRAINTS": -16,
              "INVALID_ROBOT_STATE": -17, "START_STATE_INVALID": -26, "GOAL_STATE_INVALID": -27}
    for k, v in moveit.items():
        assert ErrorCode.names()[k] == v
    assert len(set(ErrorCode.names().values())) == len(ErrorCode.names())


def test_training_status_constants():
    c = I.constants("ntrl_msgs/msg/TrainingStatus")
    assert c == {"IDLE": 0, "TRAINING": 1, "DONE": 2, "FAILED": 3}
    assert {"stamp", "state", "epoch", "epochs", "loss", "error_estimate", "checkpoint_path"} <= set(
        I.field_names("ntrl_msgs/msg/TrainingStatus"))


def _factory_calls(path: Path):
    """(type name, keyword names) of every ``X.new("pkg/msg/T", kw=...)`` call in a source file."""
    consts = {}
    tree = ast.parse(path.read_text())
    for node in ast.walk(tree):  # module-level NAME = "pkg/..." constants
        if isinstance(node, ast.Assign) and isinstance(node.value, ast.Constant) and isinstance(node.value.value, str):
            for t in node.targets:
                if isinstance(t, ast.Name):
                    consts[t.id] = node.value.value
    for node in ast.walk(tree):
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == "new" \
                and node.args:
            a = node.args[0]
            name = a.value if isinstance(a, ast.Constant) else consts.get(getattr(a, "id", None))
            if isinstance(name, str) and "/" in name:
                yield name, [k.arg for k in node.keywords if k.arg is not None]


def test_every_field_the_code_builds_exists():
    seen = 0
    for src in sorted((ROOT / "ntrl_ros").glob("*.py")):
        for name, kws in _factory_calls(src):
            fields = I.field_names(name)
            assert set(kws) <= set(fields), (src.name, name, set(kws) - set(fields))
            seen += 1
    assert seen >= 8
    # the fields handle() fills by dict and the request fields it reads
    assert {"error_code", "message", "planning_time", "planner", "trajectory"} == set(I.field_names(RESPONSE_TYPE))
    assert {"start", "goal", "planner", "allowed_planning_time", "obstacles"} == set(
        I.field_names("ntrl_msgs/srv/PlanPath_Request"))
    assert set(I.field_names(RESPONSE_TYPE)) - {"message"} <= set(I.field_names(EVENT_TYPE))


def _eq(a, b):
    if dataclasses.is_dataclass(a):
        return type(a).__msgtype__ == type(b).__msgtype__ and all(
            _eq(getattr(a, f.name), getattr(b, f.name)) for f in dataclasses.fields(a))
    if isinstance(a, np.ndarray):
        return a.dtype == np.asarray(b).dtype and np.array_equal(a, b, equal_nan=a.dtype.kind == "f")
    if isinstance(a, list):
        return len(a) == len(b) and all(_eq(x, y) for x, y in zip(a, b))
    if isinstance(a, float) and np.isnan(a):
        return np.isnan(b)
    return a == b


def _samples():
    f = I.MsgFactory()
    names = ["x", "y", "z"]
    cloud = xyz_to_pointcloud2(np.arange(12.0).reshape(4, 3), "map", (5, 6))
    svc = PlanService(None)  # NO_MODEL, but a complete response
    req = f.new("ntrl_msgs/srv/PlanPath_Request", start=joint_state_msg(names, [0.1, 0.2, 0.3], 1.5),
                goal=joint_state_msg(names, [1.0, 2.0, 3.0]), planner="fmm", allowed_planning_time=2.5,
                obstacles=cloud)
    resp = svc.handle(req)
    assert resp.error_code == ErrorCode.NO_MODEL
    point = f.new("trajectory_msgs/msg/JointTrajectoryPoint", positions=f.float64s([1, 2, 3]),
                  time_from_start=f.new("builtin_interfaces/msg/Duration", sec=1, nanosec=5))
    resp.trajectory = f.new("trajectory_msgs/msg/JointTrajectory", joint_names=names, points=[point, point])
    status = f.new("ntrl_msgs/msg/TrainingStatus", stamp=time_msg(3.25), state=1, epoch=7, epochs=100, loss=0.5,
                   error_estimate=float("nan"), checkpoint_path="/tmp/run/checkpoint.pt", message="training")
    return [req, resp, svc.event(req, resp, 12.5, 0.01), status]


@pytest.mark.parametrize("i", range(4))
def test_cdr_round_trip(i):
    store = I.typestore()
    msg = _samples()[i]
    for little in (True, False):
        raw = store.serialize_cdr(msg, msg.__msgtype__, little_endian=little)
        back = store.deserialize_cdr(bytes(raw), msg.__msgtype__)
        assert _eq(msg, back)


def test_mcap_ros2_decodes_what_rosbags_encodes():
    """An independent decoder (mcap-ros2-support) reads our CDR with the same .msg text."""
    from mcap_ros2._dynamic import generate_dynamic

    store = I.typestore()
    status = _samples()[3]
    raw = bytes(store.serialize_cdr(status, status.__msgtype__))
    text = (ROOT / "msg_defs/msg/TrainingStatus.msg").read_text()
    schema = text + "\n" + "=" * 80 + "\nMSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n"
    decoders = generate_dynamic("ntrl_msgs/msg/TrainingStatus", schema)
    m = decoders["ntrl_msgs/msg/TrainingStatus"](raw)
    assert (m.state, m.epoch, m.epochs, m.checkpoint_path) == (1, 7, 100, "/tmp/run/checkpoint.pt")
    assert m.stamp.sec == 3 and m.stamp.nanosec == 250_000_000


def test_interface_package_lists_every_definition():
    d = ROOT / "msg_defs"
    files = sorted(str(p.relative_to(d)) for p in list(d.glob("msg/*.msg")) + list(d.glob("srv/*.srv")))
    cmake = (d / "CMakeLists.txt").read_text()
    listed = sorted(re.findall(r'"((?:msg|srv)/\w+\.(?:msg|srv))"', cmake))
    assert listed == files
    assert "rosidl_generate_interfaces" in cmake and "DEPENDENCIES" in cmake
    pkg = ET.parse(d / "package.xml").getroot()
    assert pkg.get("format") == "3" and pkg.findtext("name") == "ntrl_msgs"
    assert pkg.findtext("member_of_group") == "rosidl_interface_packages"
    deps = {e.text for e in pkg.findall("depend")}
    assert {"builtin_interfaces", "std_msgs", "sensor_msgs", "trajectory_msgs"} <= deps
    # every package a definition references is a dependency
    used = set()
    for f in files:
        used |= set(re.findall(r"^\s*(\w+)/\w+", (d / f).read_text(), flags=re.M))
    assert used <= deps


def test_core_stays_ros_free():
    """ntrl_core never imports rclpy, and ntrl_ros only from inside the command line's functions
    (the one place allowed to reach across); importing the core loads no ROS module."""
    for src in (ROOT / "ntrl_core").rglob("*.py"):
        text = src.read_text()
        assert not re.search(r"^\s*(from|import)\s+rclpy\b", text, flags=re.M), src
        assert not re.search(r"^(from|import)\s+ntrl_ros\b", text, flags=re.M), src  # module level
        if src.name != "cli.py":
            assert not re.search(r"^\s*(from|import)\s+ntrl_ros\b", text, flags=re.M), src
    code = ("import sys, ntrl_core.cli, ntrl_core.run, ntrl_core.train; "
            "bad = [m for m in sys.modules if m.split('.')[0] in ('ntrl_ros', 'rclpy', 'rosbags')]; "
            "assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=ROOT)
