"""RunBag: a rosbag2 (MCAP storage) log of an ntrl node's run, ROS-free, readable after a crash.

Durability: rosbags' MCAP writer keeps the current chunk (up to 1 MiB of messages, plus the
schema and channel records of the first chunk) in memory and writes the summary and footer only
at ``close()``; metadata.yaml is also written at close. A process killed mid-run therefore
leaves an MCAP file that holds nothing of its last MiB and no index. So RunBag writes the bag in
*segments*, as ``ros2 bag record --max-bag-duration`` does: every ``split_s`` seconds (wall
clock) the open segment is closed (a complete, indexed MCAP file), moved into the bag as
``<bag>_<i>.mcap`` and metadata.yaml is rewritten atomically to list every finished file. A
crash loses only the open segment (its temporary directory ``.segment_<i>/`` is left behind and
ignored by readers). One rosbag2 bag, many files: readers (``ros2 bag play``, rosbags'
AnyReader) read them as one.

Topics (``TOPICS``): /ntrl/parameters (std_msgs/String: YAML of the node's parameters, once),
/ntrl/cloud (sensor_msgs/PointCloud2, every ``cloud_every``-th kept), /ntrl/training_status
(ntrl_msgs/TrainingStatus), /ntrl/plan_events (ntrl_msgs/PlanEvent), /ntrl/path (nav_msgs/Path).
Messages are rosbags objects (serialised with the typestore) or already-serialised CDR bytes
(``rclpy.serialization.serialize_message`` on a ROS machine).

``read_bag`` reads a bag back with AnyReader (types decoded from the stored schemas);
``read_bag_mcap`` is an independent cross-check with the ``mcap`` + ``mcap_ros2`` packages.
"""
from __future__ import annotations

import queue
import shutil
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from .interfaces import MsgFactory
from .interfaces import typestore as ntrl_typestore

TOPICS: dict[str, str] = {
    "/ntrl/parameters": "std_msgs/msg/String",
    "/ntrl/cloud": "sensor_msgs/msg/PointCloud2",
    "/ntrl/training_status": "ntrl_msgs/msg/TrainingStatus",
    "/ntrl/plan_events": "ntrl_msgs/msg/PlanEvent",
    "/ntrl/path": "nav_msgs/msg/Path",
}
PARAMETERS, CLOUD, STATUS, EVENTS, PATH = TOPICS
BAG_VERSION = 9  # rosbag2 metadata version Jazzy writes


class BagError(RuntimeError):
    """A bag cannot be written or read."""


def stamp_ns(stamp: Any) -> int:
    """builtin_interfaces/Time (or a Header, or float seconds) -> int nanoseconds."""
    if hasattr(stamp, "stamp"):
        stamp = stamp.stamp
    if hasattr(stamp, "sec"):
        return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)
    return int(round(float(stamp) * 1e9))


def new_bag_path(bag_dir: str | Path, node: str) -> Path:
    """bag_dir/<node>_<date>_<time>, with _1, _2, ... when a node started in the same second
    (a respawn, a second instance) already took that name: RunBag refuses an existing bag."""
    stem = Path(bag_dir) / time.strftime(f"{node}_%Y%m%d_%H%M%S")
    path, i = stem, 0
    while path.exists():
        i += 1
        path = stem.with_name(f"{stem.name}_{i}")
    return path


class RunBag:
    """A segmented rosbag2 directory in MCAP storage; thread-safe.

    path: the bag directory (must not exist). typestore: rosbags Typestore with ntrl_msgs
    (default ``interfaces.typestore()``). split_s: seconds of wall clock per file (0 = one file,
    written at close). cloud_every: keep every Nth cloud given to ``write_cloud``.
    background: ``write`` only queues the message and a worker thread serialises and writes it,
    so a service callback does not wait for the disk (the nodes use this, with CDR bytes); a
    queued message object must not be changed afterwards. An error in the worker is raised by
    the next ``write``, ``flush`` or ``close`` (which first drains the queue).
    """

    def __init__(self, path: str | Path, typestore: Any = None, split_s: float = 5.0, cloud_every: int = 1,
                 topics: dict[str, str] | None = None, background: bool = False) -> None:
        from rosbags.rosbag2 import StoragePlugin, Writer

        self._Writer, self._plugin = Writer, StoragePlugin.MCAP
        self.path = Path(path)
        if self.path.exists():
            raise BagError(f"bag {self.path} exists already, not overwriting")
        if cloud_every < 1:
            raise ValueError(f"cloud_every must be >= 1, got {cloud_every}")
        self.store = typestore or ntrl_typestore()
        self.split_s = float(split_s)
        self.cloud_every = int(cloud_every)
        self.topics = dict(TOPICS if topics is None else topics)
        self.path.mkdir(parents=True)
        self._lock = threading.RLock()
        self._files: list[dict] = []  # metadata.yaml of every finished segment
        self._index = 0
        self._writer = None
        self._conns: dict[str, Any] = {}
        self._opened = 0.0
        self._written = 0  # messages in the open segment
        self._clouds_seen = 0
        self.closed = False
        self._queue: queue.SimpleQueue | None = None
        self._error: BaseException | None = None
        if background:
            self._queue = queue.SimpleQueue()
            self._worker = threading.Thread(target=self._drain, name=f"bag {self.path.name}", daemon=True)
            self._worker.start()

    # --- segments ------------------------------------------------------------------------

    def _open_segment(self) -> None:
        tmp = self.path / f".segment_{self._index}"
        w = self._Writer(tmp, version=BAG_VERSION, storage_plugin=self._plugin)
        w.open()
        # every file gets every connection: each MCAP file must carry its own schemas
        self._conns = {t: w.add_connection(t, ty, typestore=self.store) for t, ty in self.topics.items()}
        self._writer, self._opened, self._written = w, time.monotonic(), 0

    def _close_segment(self) -> None:
        w, self._writer = self._writer, None
        if w is None:
            return
        if self._written == 0:  # nothing worth a file
            w.abort()
            shutil.rmtree(w.path, ignore_errors=True)
            return
        w.close()
        seg = w.path
        name = f"{self.path.name}_{self._index}.mcap"
        (seg / f"{seg.name}.mcap").replace(self.path / name)
        info = yaml.safe_load((seg / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
        shutil.rmtree(seg, ignore_errors=True)
        info["files"][0]["path"] = name
        self._files.append(info)
        self._index += 1
        self._write_metadata()

    def _write_metadata(self) -> None:
        """metadata.yaml over every finished segment, replaced atomically."""
        segs = self._files
        start = min(s["starting_time"]["nanoseconds_since_epoch"] for s in segs)
        end = max(s["starting_time"]["nanoseconds_since_epoch"] + s["duration"]["nanoseconds"] for s in segs)
        topics: dict[str, dict] = {}
        for s in segs:
            for t in s["topics_with_message_count"]:
                name = t["topic_metadata"]["name"]
                if name in topics:
                    topics[name]["message_count"] += t["message_count"]
                else:
                    topics[name] = {"topic_metadata": t["topic_metadata"], "message_count": t["message_count"]}
        files = [s["files"][0] for s in segs]
        info = dict(segs[0])
        info.update(relative_file_paths=[f["path"] for f in files], files=files,
                    starting_time={"nanoseconds_since_epoch": start}, duration={"nanoseconds": end - start},
                    message_count=sum(s["message_count"] for s in segs),
                    topics_with_message_count=list(topics.values()))
        tmp = self.path / "metadata.yaml.tmp"
        tmp.write_text(yaml.safe_dump({"rosbag2_bagfile_information": info}, sort_keys=False))
        tmp.replace(self.path / "metadata.yaml")

    def roll(self) -> None:
        """Finish the open segment now (it becomes readable); the next write opens a new one."""
        with self._lock:
            self._close_segment()

    def poll(self) -> None:
        """Roll the segment if it is older than split_s (call from a timer when writes are rare)."""
        with self._lock:
            if self._writer is not None and self.split_s > 0 and time.monotonic() - self._opened >= self.split_s:
                self._close_segment()

    # --- writing -------------------------------------------------------------------------

    def write(self, topic: str, msg: Any, t_ns: int | None = None) -> None:
        """Write one message (rosbags object or CDR bytes) at bag time t_ns (default: now)."""
        if self.closed:
            raise BagError(f"bag {self.path} is closed")
        if topic not in self.topics:
            raise BagError(f"topic {topic} is not one of this bag's {list(self.topics)}")
        if self._queue is not None:
            self._raise_worker_error()
            self._queue.put((topic, msg, time.time_ns() if t_ns is None else int(t_ns)))
            return
        self._write_now(topic, msg, t_ns)

    def flush(self) -> None:
        """Wait until every queued message is written; raises a queued write's error."""
        if self._queue is not None and not self.closed:
            done = threading.Event()
            self._queue.put(done)
            done.wait()
        self._raise_worker_error()

    def _raise_worker_error(self) -> None:
        err, self._error = self._error, None
        if err is not None:
            raise BagError(f"bag {self.path}: a queued write failed: {err}") from err

    def _drain(self) -> None:
        """The background worker: write queued messages until the None that close() sends."""
        while True:
            item = self._queue.get()
            if item is None:
                return
            if isinstance(item, threading.Event):  # flush()
                item.set()
                continue
            try:
                self._write_now(*item)
            except Exception as e:  # noqa: BLE001 - reported by the next write() / close()
                self._error = e

    def _write_now(self, topic: str, msg: Any, t_ns: int | None) -> None:
        with self._lock:
            # serialise first: a message that does not fit its topic's type must not open a segment
            if isinstance(msg, (bytes, bytearray, memoryview)):
                data = bytes(msg)
            else:
                data = self.store.serialize_cdr(msg, self.topics[topic])
            self.poll()
            if self._writer is None:
                self._open_segment()
            self._writer.write(self._conns[topic], time.time_ns() if t_ns is None else int(t_ns), data)
            self._written += 1

    def write_parameters(self, params: dict, t_ns: int | None = None) -> None:
        """The node's parameters as YAML in one std_msgs/String."""
        text = yaml.safe_dump(_plain(params), sort_keys=True)
        self.write(PARAMETERS, MsgFactory().new("std_msgs/msg/String", data=text), t_ns)

    def write_cloud(self, msg: Any, t_ns: int | None = None) -> bool:
        """Write the cloud if it is an every-Nth one; returns whether it was written."""
        with self._lock:
            keep = self._clouds_seen % self.cloud_every == 0
            self._clouds_seen += 1
            if keep:
                self.write(CLOUD, msg, t_ns)
            return keep

    def close(self) -> None:
        """Write what is queued, finish the open segment; raises a queued write's error."""
        if self._queue is not None and not self.closed:
            self._queue.put(None)
            self._worker.join()
        with self._lock:
            if not self.closed:
                self._close_segment()
                self.closed = True
        self._raise_worker_error()

    def __enter__(self) -> RunBag:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _plain(v: Any) -> Any:
    """Parameters -> YAML-safe builtins (numpy scalars, tuples)."""
    if isinstance(v, dict):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple, np.ndarray)):
        return [_plain(x) for x in v]
    if isinstance(v, np.generic):
        return v.item()
    return v


def trajectory_to_path(trajectory: Any, factory: MsgFactory | None = None, frame_id: str | None = None):
    """trajectory_msgs/JointTrajectory of a gantry (joints x, y, z) -> nav_msgs/Path for RViz.

    Joints named x, y, z give the position (missing ones are 0); other joints are ignored.
    Each pose is stamped header.stamp + time_from_start.
    """
    from .conversions import time_msg

    f = factory or MsgFactory()
    names = [str(n) for n in trajectory.joint_names]
    idx = {a: names.index(a) for a in "xyz" if a in names}
    t0 = stamp_ns(trajectory.header.stamp) * 1e-9
    frame = str(trajectory.header.frame_id) if frame_id is None else frame_id
    poses = []
    for p in trajectory.points:
        q = np.asarray(p.positions, dtype=np.float64)
        xyz = {a: float(q[i]) for a, i in idx.items()}
        t = t0 + float(p.time_from_start.sec) + float(p.time_from_start.nanosec) * 1e-9
        pose = f.new("geometry_msgs/msg/Pose", position=f.new("geometry_msgs/msg/Point", **xyz),
                     orientation=f.new("geometry_msgs/msg/Quaternion", w=1.0))
        poses.append(f.new("geometry_msgs/msg/PoseStamped",
                           header=f.new("std_msgs/msg/Header", stamp=time_msg(t, f), frame_id=frame), pose=pose))
    return f.new("nav_msgs/msg/Path", header=f.new("std_msgs/msg/Header", stamp=trajectory.header.stamp,
                                                   frame_id=frame), poses=poses)


# --- reading ---------------------------------------------------------------------------------


def read_bag(path: str | Path, topics: list[str] | None = None) -> list[tuple[str, int, Any]]:
    """Every message of a rosbag2 bag (any storage) as (topic, time_ns, msg), in time order.

    Uses rosbags' AnyReader, which decodes custom types (ntrl_msgs) from the bag's own schemas.
    """
    from rosbags.highlevel import AnyReader

    out = []
    with AnyReader([Path(path)]) as reader:
        conns = [c for c in reader.connections if topics is None or c.topic in topics]
        for conn, t, raw in reader.messages(connections=conns):
            out.append((conn.topic, int(t), reader.deserialize(raw, conn.msgtype)))
    out.sort(key=lambda m: m[1])
    return out


def bag_files(path: str | Path) -> list[Path]:
    """The storage files metadata.yaml lists (the finished segments), in order."""
    p = Path(path)
    meta = p / "metadata.yaml"
    if not meta.is_file():
        raise BagError(f"{p} has no metadata.yaml (no finished segment)")
    info = yaml.safe_load(meta.read_text())["rosbag2_bagfile_information"]
    return [p / Path(f).name for f in info["relative_file_paths"]]


def read_bag_mcap(path: str | Path, topics: list[str] | None = None) -> list[tuple[str, int, Any]]:
    """Cross-check reader: the bag's MCAP files through ``mcap`` + ``mcap_ros2`` (no rosbags).

    Returns (topic, log_time_ns, decoded message) in time order; mcap_ros2 decodes to its own
    dynamic objects (PointCloud2.data is bytes).
    """
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    out = []
    for f in bag_files(path):
        with open(f, "rb") as fh:
            reader = make_reader(fh, decoder_factories=[DecoderFactory()])
            for _schema, channel, message, decoded in reader.iter_decoded_messages(topics=topics):
                out.append((channel.topic, int(message.log_time), decoded))
    out.sort(key=lambda m: m[1])
    return out
