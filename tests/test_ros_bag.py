"""RunBag: rosbag2 MCAP bags of a run, read back with rosbags' AnyReader and with mcap + mcap_ros2."""
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from ntrl_ros.bag import (
    CLOUD,
    EVENTS,
    PARAMETERS,
    PATH,
    STATUS,
    BagError,
    RunBag,
    bag_files,
    read_bag,
    read_bag_mcap,
    trajectory_to_path,
)
from ntrl_ros.conversions import pointcloud2_to_xyz, time_msg, xyz_to_pointcloud2
from ntrl_ros.interfaces import MsgFactory

ROOT = Path(__file__).resolve().parent.parent
F = MsgFactory()
NAMES = ["x", "y", "z"]


def _event(i: int):
    from ntrl_ros.planning import make_request

    req = make_request(np.array([0.1, 0.2, 0.3]) + i, np.array([1.0, 1.0, 1.0]), NAMES, planner="rrtconnect")
    q = np.array([[0.1, 0.2, 0.3], [0.5, 0.5, 1.5], [1.0, 1.0, 1.0]])
    pts = [F.new("trajectory_msgs/msg/JointTrajectoryPoint", positions=F.float64s(p),
                 time_from_start=F.new("builtin_interfaces/msg/Duration", sec=k)) for k, p in enumerate(q)]
    traj = F.new("trajectory_msgs/msg/JointTrajectory", joint_names=NAMES, points=pts,
                 header=F.new("std_msgs/msg/Header", frame_id="world", stamp=time_msg(5.0)))
    ev = F.new("ntrl_msgs/msg/PlanEvent", stamp=time_msg(5.0 + i), latency=0.01, start=req.start, goal=req.goal,
               requested_planner="rrtconnect", error_code=1, message="ok", planner="rrtconnect", trajectory=traj)
    return ev, traj


def _write_all(path, **kw):
    rng = np.random.default_rng(0)
    clouds = [rng.uniform(0, 1, (50, 3)) for _ in range(6)]
    with RunBag(path, **kw) as bag:
        bag.write_parameters({"voxel": 0.02, "bounds": [[0, 0, 0], [2, 2, 2]], "v": np.float64(0.5)}, 1_000)
        kept = [bag.write_cloud(xyz_to_pointcloud2(c, "world", 1.0 + i), 1_000_000_000 + i) for i, c in
                enumerate(clouds)]
        bag.write(STATUS, F.new("ntrl_msgs/msg/TrainingStatus", state=1, epoch=3, epochs=10, loss=0.5,
                                error_estimate=float("nan"), checkpoint_path="/tmp/x"), 3_000_000_000)
        ev, traj = _event(0)
        bag.write(EVENTS, ev, 5_000_000_000)
        bag.write(PATH, trajectory_to_path(traj), 5_000_000_001)
    return clouds, kept


@pytest.mark.parametrize("background", [False, True])
@pytest.mark.parametrize("split_s", [0.0, 1e-9])  # one file; a new file for every message
def test_bag_reads_back_both_ways(tmp_path, split_s, background):
    clouds, kept = _write_all(tmp_path / "bag", split_s=split_s, cloud_every=2, background=background)
    assert kept == [True, False] * 3
    files = bag_files(tmp_path / "bag")
    assert len(files) == (1 if split_s == 0 else 7) and all(f.is_file() for f in files)
    meta = yaml.safe_load((tmp_path / "bag" / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["storage_identifier"] == "mcap" and meta["message_count"] == 7 and meta["version"] == 9
    counts = {t["topic_metadata"]["name"]: t["message_count"] for t in meta["topics_with_message_count"]}
    assert counts == {PARAMETERS: 1, CLOUD: 3, STATUS: 1, EVENTS: 1, PATH: 1}
    for reader in (read_bag, read_bag_mcap):
        msgs = reader(tmp_path / "bag")
        assert [m[0] for m in msgs] == [PARAMETERS, CLOUD, CLOUD, CLOUD, STATUS, EVENTS, PATH], reader
        assert [m[1] for m in msgs][:2] == [1_000, 1_000_000_000]
        params = yaml.safe_load(msgs[0][2].data)
        assert params["voxel"] == 0.02 and params["v"] == 0.5
        for (_, _, m), c in zip(msgs[1:4], clouds[::2]):
            np.testing.assert_allclose(pointcloud2_to_xyz(m), c, atol=1e-6)  # float32 on the wire
        st = msgs[4][2]
        assert st.state == 1 and st.epoch == 3 and np.isnan(st.error_estimate)
        ev = msgs[5][2]
        assert ev.error_code == 1 and list(ev.trajectory.joint_names) == NAMES
        assert len(ev.trajectory.points) == 3 and list(ev.start.name) == NAMES
        path = msgs[6][2]
        assert [p.pose.position.z for p in path.poses] == [0.3, 1.5, 1.0]
        assert path.poses[1].header.stamp.sec == 6


def test_bag_refuses_existing_path_unknown_topic_and_writes_after_close(tmp_path):
    (tmp_path / "b").mkdir()
    with pytest.raises(BagError, match="exists"):
        RunBag(tmp_path / "b")
    bag = RunBag(tmp_path / "c")
    with pytest.raises(BagError, match="not one of"):
        bag.write("/other", F.new("std_msgs/msg/String"))
    bag.write(PARAMETERS, F.new("std_msgs/msg/String", data="x"))
    bag.close()
    bag.close()  # idempotent
    with pytest.raises(BagError, match="closed"):
        bag.write(PARAMETERS, F.new("std_msgs/msg/String"))
    assert len(read_bag(tmp_path / "c")) == 1


def test_background_write_errors_surface_and_lose_nothing_else(tmp_path):
    bag = RunBag(tmp_path / "b", split_s=0, background=True)
    bag.write(PARAMETERS, F.new("std_msgs/msg/String", data="first"), 1)
    bag.write(STATUS, F.new("std_msgs/msg/String", data="wrong type"), 2)  # fails in the worker
    with pytest.raises(BagError, match="queued write failed"):
        bag.flush()  # waits for the worker, then reports the failure once
    bag.write(PARAMETERS, F.new("std_msgs/msg/String", data="third"), 3)
    bag.close()
    msgs = read_bag(tmp_path / "b")
    assert [(m[0], m[2].data) for m in msgs] == [(PARAMETERS, "first"), (PARAMETERS, "third")]


def test_cdr_bytes_are_written_as_is(tmp_path):
    from ntrl_ros.interfaces import typestore

    msg = F.new("std_msgs/msg/String", data="pre-serialised")
    raw = typestore().serialize_cdr(msg, "std_msgs/msg/String")  # what rclpy's serialize_message gives
    with RunBag(tmp_path / "b", split_s=0) as bag:
        bag.write(PARAMETERS, bytes(raw), 7)
    assert read_bag(tmp_path / "b")[0][2].data == "pre-serialised"
    assert read_bag_mcap(tmp_path / "b")[0][2].data == "pre-serialised"


WRITER = textwrap.dedent("""
    import sys, time
    import numpy as np
    from ntrl_ros.bag import RunBag, STATUS
    from ntrl_ros.interfaces import MsgFactory
    f = MsgFactory()
    bag = RunBag(sys.argv[1], split_s=0.3)
    i = 0
    while True:  # forever, until killed
        bag.write(STATUS, f.new("ntrl_msgs/msg/TrainingStatus", state=1, epoch=i), time.time_ns())
        i += 1
        if i == 5:
            print("ready", flush=True)
        time.sleep(0.02)
""")


def test_sigkilled_writer_leaves_readable_segments(tmp_path):
    bag = tmp_path / "bag"
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    p = subprocess.Popen([sys.executable, "-c", WRITER, str(bag)], stdout=subprocess.PIPE, env=env)
    try:
        assert p.stdout.readline().strip() == b"ready"
        deadline = time.monotonic() + 30
        while len(list(bag.glob("bag_*.mcap"))) < 2 and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.15)  # kill in the middle of a segment
    finally:
        p.send_signal(signal.SIGKILL)
        p.wait()
    assert len(bag_files(bag)) >= 2  # metadata.yaml lists only finished segments
    assert any(d.name.startswith(".segment_") for d in bag.iterdir())  # the open one, lost
    a, b = read_bag(bag), read_bag_mcap(bag)
    epochs = [m[2].epoch for m in a]
    assert len(epochs) >= 10 and epochs == list(range(len(epochs)))  # a gap-free prefix
    assert [m[2].epoch for m in b] == epochs and [m[1] for m in b] == [m[1] for m in a]
