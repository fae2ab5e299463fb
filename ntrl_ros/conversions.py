"""ROS message <-> numpy conversions, ROS-free: clouds, joint states, times; cloud filters.

Messages are duck-typed: anything with the ROS field names works (rclpy's generated classes,
rosbags' dataclasses, mcap-ros2's decoded objects). PointCloud2.data arrives as array.array('B')
(rclpy), numpy uint8 (rosbags) or bytes (mcap-ros2); all are read through one memoryview with
numpy, never per point in Python. Messages are built through an ``interfaces.MsgFactory``
(rosbags by default, ``MsgFactory("rclpy")`` on a ROS machine).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from .interfaces import MsgFactory

# sensor_msgs/PointField datatypes -> numpy type codes (byte order added per cloud)
POINTFIELD_DTYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
FLOAT32, FLOAT64 = 7, 8

_DEFAULT_FACTORY: MsgFactory | None = None


def _factory(f: MsgFactory | None) -> MsgFactory:
    global _DEFAULT_FACTORY
    if f is not None:
        return f
    if _DEFAULT_FACTORY is None:
        _DEFAULT_FACTORY = MsgFactory("rosbags")
    return _DEFAULT_FACTORY


def _as_buffer(data: Any) -> memoryview:
    """A flat byte memoryview over PointCloud2.data of any backend (no copy where possible)."""
    if isinstance(data, np.ndarray):
        if data.dtype != np.uint8:
            raise ValueError(f"PointCloud2.data must hold uint8, got {data.dtype}")
        return memoryview(np.ascontiguousarray(data).reshape(-1)).cast("B")
    try:
        mv = memoryview(data)
    except TypeError:
        try:  # a plain list of ints (some bridges)
            return memoryview(np.asarray(data, dtype=np.uint8))
        except (TypeError, ValueError, OverflowError) as e:
            raise ValueError(f"PointCloud2.data is not a byte buffer: {e}") from None
    if mv.ndim != 1 or mv.itemsize != 1:
        mv = mv.cast("B") if mv.contiguous else memoryview(mv.tobytes())
    return mv


# --- PointCloud2 ---------------------------------------------------------------------------


def pointcloud2_to_xyz(msg: Any, transform: StaticTransform | None = None, keep_invalid: bool = False) -> np.ndarray:
    """PointCloud2 -> (N, 3) float64 x, y, z, in the cloud's frame (or ``transform``'s target).

    Honours field offsets in any order, point_step padding, row_step padding of organised
    clouds (height > 1), is_bigendian, FLOAT32/FLOAT64 coordinates; other fields are ignored.
    Points with a NaN/inf coordinate are dropped unless keep_invalid. An empty cloud
    (height * width == 0) gives (0, 3) whatever its fields. Raises ValueError for missing or
    duplicate x/y/z fields, non-float coordinate types, fields that overflow point_step,
    row_step < width * point_step, or data shorter than row_step * height.
    """
    try:
        height, width = int(msg.height), int(msg.width)
        point_step, row_step = int(msg.point_step), int(msg.row_step)
        big = bool(msg.is_bigendian)
        fields = list(msg.fields)
    except (AttributeError, TypeError) as e:
        raise ValueError(f"not a PointCloud2: {e}") from None
    if min(height, width, point_step, row_step) < 0:
        raise ValueError("PointCloud2 height, width, point_step and row_step must be >= 0")
    n = height * width
    if n == 0:
        return np.zeros((0, 3))
    found: dict[str, tuple[int, int]] = {}
    for f in fields:
        name = str(f.name)
        if name in ("x", "y", "z"):
            if name in found:
                raise ValueError(f"PointCloud2 has two '{name}' fields")
            found[name] = (int(f.offset), int(f.datatype))
    missing = [a for a in "xyz" if a not in found]
    if missing:
        raise ValueError(f"PointCloud2 lacks field(s) {', '.join(missing)} (has {[str(f.name) for f in fields]})")
    order = ">" if big else "<"
    formats, offsets = [], []
    for a in "xyz":
        off, dt = found[a]
        if dt not in (FLOAT32, FLOAT64):
            code = POINTFIELD_DTYPES.get(dt, f"unknown {dt}")
            raise ValueError(f"field {a} has datatype {dt} ({code}); only FLOAT32 (7) and FLOAT64 (8) are supported")
        size = 4 if dt == FLOAT32 else 8
        if off < 0 or off + size > point_step:
            raise ValueError(f"field {a} (offset {off}, {size} bytes) does not fit in point_step {point_step}")
        formats.append(order + POINTFIELD_DTYPES[dt])
        offsets.append(off)
    if row_step < width * point_step:
        raise ValueError(f"row_step {row_step} < width {width} * point_step {point_step}")
    buf = _as_buffer(msg.data)
    need = row_step * height
    if len(buf) < need:
        raise ValueError(f"PointCloud2.data has {len(buf)} bytes, needs row_step * height = {need}")
    try:
        dt = np.dtype({"names": ["x", "y", "z"], "formats": formats, "offsets": offsets, "itemsize": point_step})
    except (ValueError, TypeError) as e:  # e.g. overlapping fields numpy refuses
        raise ValueError(f"bad PointCloud2 field layout: {e}") from None
    # one strided view over the buffer: rows row_step apart, points point_step apart
    view = np.ndarray((height, width), dtype=dt, buffer=buf, strides=(row_step, point_step))
    cols = [view[a].reshape(-1) for a in "xyz"]  # strided views, no copy yet
    if keep_invalid:
        out = np.empty((n, 3), dtype=np.float64)
        for i in range(3):
            out[:, i] = cols[i]
    else:
        # mask on the raw columns, then gather only the valid points: one output allocation,
        # several times faster than isfinite(out).all(axis=1) and out[ok] on (N, 3) rows
        ok = np.isfinite(cols[0])
        ok &= np.isfinite(cols[1])
        ok &= np.isfinite(cols[2])
        idx = None if ok.all() else np.flatnonzero(ok)
        out = np.empty((n if idx is None else len(idx), 3), dtype=np.float64)
        for i in range(3):
            out[:, i] = cols[i] if idx is None else cols[i][idx]
    if transform is not None:
        out = transform.apply(out)
    return out


def xyz_to_pointcloud2(
    points: np.ndarray,
    frame_id: str = "",
    stamp: float | tuple[int, int] = 0.0,
    factory: MsgFactory | None = None,
    datatype: int = FLOAT32,
    point_step: int | None = None,
    big_endian: bool = False,
    height: int = 1,
):
    """(N, 3) points -> PointCloud2 with fields x, y, z at offsets 0, s, 2s (s = 4 or 8 bytes).

    point_step > 3 s leaves zero padding after z; height > 1 makes an organised cloud of
    N / height columns. stamp is seconds or (sec, nanosec).
    """
    f = _factory(factory)
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if datatype not in (FLOAT32, FLOAT64):
        raise ValueError("datatype must be FLOAT32 (7) or FLOAT64 (8)")
    size = 4 if datatype == FLOAT32 else 8
    step = 3 * size if point_step is None else int(point_step)
    if step < 3 * size:
        raise ValueError(f"point_step {step} is smaller than 3 coordinates of {size} bytes")
    if height < 1 or len(p) % height:
        raise ValueError(f"{len(p)} points do not fill {height} rows")
    rec = np.zeros((len(p), step), dtype=np.uint8)
    coords = p.astype(("<" if not big_endian else ">") + ("f4" if size == 4 else "f8"))
    rec[:, : 3 * size] = coords.view(np.uint8).reshape(len(p), 3 * size)
    width = len(p) // height if len(p) else 0
    fields = [f.new("sensor_msgs/msg/PointField", name=a, offset=i * size, datatype=datatype, count=1)
              for i, a in enumerate("xyz")]
    return f.new(
        "sensor_msgs/msg/PointCloud2",
        header=header_msg(frame_id, stamp, f),
        height=height if len(p) else 0,
        width=width,
        fields=fields,
        is_bigendian=bool(big_endian),
        point_step=step,
        row_step=step * width,
        data=f.uint8s(rec.reshape(-1)),
        is_dense=bool(np.isfinite(p).all()),
    )


# --- frames ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class StaticTransform:
    """p_target = R(q) p_source + t; quaternion (x, y, z, w) as in geometry_msgs."""

    translation: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rotation: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)

    def __post_init__(self) -> None:
        t = np.asarray(self.translation, dtype=np.float64)
        q = np.asarray(self.rotation, dtype=np.float64)
        if t.shape != (3,) or q.shape != (4,) or not (np.isfinite(t).all() and np.isfinite(q).all()):
            raise ValueError("transform needs a finite translation (3,) and quaternion (x, y, z, w)")
        if abs(np.linalg.norm(q) - 1.0) > 1e-3:
            raise ValueError(f"quaternion {tuple(q)} is not normalised (|q| = {np.linalg.norm(q):.4g})")

    @property
    def matrix(self) -> np.ndarray:
        """(3, 3) rotation matrix."""
        x, y, z, w = np.asarray(self.rotation, dtype=np.float64) / np.linalg.norm(self.rotation)
        return np.array([
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ])

    def apply(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) -> (N, 3) in the target frame."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        return p @ self.matrix.T + np.asarray(self.translation, dtype=np.float64)


# --- filters ---------------------------------------------------------------------------------


def crop_to_bounds(points: np.ndarray, lower: np.ndarray, upper: np.ndarray, mask: bool = False) -> np.ndarray:
    """Keep the points with lower <= p <= upper on every axis. points: (N, d); lower, upper: (d,).
    mask: return the (N,) bool selection instead of the points."""
    p = np.asarray(points, dtype=np.float64)
    lo, hi = np.asarray(lower, dtype=np.float64), np.asarray(upper, dtype=np.float64)
    if p.ndim != 2 or lo.shape != (p.shape[1],) or hi.shape != (p.shape[1],):
        raise ValueError(f"points (N, d) and bounds (d,) expected, got {p.shape}, {lo.shape}, {hi.shape}")
    keep = np.all((p >= lo) & (p <= hi), axis=1)
    return keep if mask else p[keep]


# voxel keys pack 3 signed 21-bit voxel indices into one int64 (±1e6 voxels per axis)
_BITS = 21
_HALF = 1 << (_BITS - 1)
_MASK = (1 << _BITS) - 1


def voxel_keys(points: np.ndarray, voxel: float) -> np.ndarray:
    """(N, 3) points -> (N,) int64 keys of their voxels (cubes of edge ``voxel`` from the origin)."""
    if not (voxel > 0 and np.isfinite(voxel)):
        raise ValueError(f"voxel size must be a positive number, got {voxel}")
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    idx = np.floor(p / voxel)
    if p.size and (np.abs(idx).max() >= _HALF - 1 or not np.isfinite(idx).all()):
        raise ValueError(f"points are too far from the origin for voxel {voxel} (max |index| {_HALF - 1})")
    i = idx.astype(np.int64) + _HALF
    return (i[:, 0] << (2 * _BITS)) | (i[:, 1] << _BITS) | i[:, 2]


def voxel_centers(keys: np.ndarray, voxel: float) -> np.ndarray:
    """(M,) keys -> (M, 3) voxel centre points."""
    k = np.asarray(keys, dtype=np.int64)
    i = np.stack([(k >> (2 * _BITS)) & _MASK, (k >> _BITS) & _MASK, k & _MASK], axis=1) - _HALF
    return (i + 0.5) * voxel


def voxel_downsample(points: np.ndarray, voxel: float) -> np.ndarray:
    """(N, 3) -> (M, 3): the centroid of the points in each occupied voxel, M <= N."""
    return voxel_downsample_with_spread(points, voxel)[0]


def voxel_downsample_with_spread(points: np.ndarray, voxel: float) -> tuple[np.ndarray, float]:
    """(N, 3) -> (centroids (M, 3), spread): spread is the largest distance of a point to its
    voxel's centroid, so that balls of radius r + spread at the centroids cover every ball of
    radius r at the points."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(p) == 0:
        return np.zeros((0, 3)), 0.0
    keys, inv = np.unique(voxel_keys(p, voxel), return_inverse=True)
    inv = inv.reshape(-1)
    counts = np.bincount(inv, minlength=len(keys)).astype(np.float64)
    sums = np.stack([np.bincount(inv, weights=p[:, j], minlength=len(keys)) for j in range(3)], axis=1)
    c = sums / counts[:, None]
    return c, float(np.sqrt(((p - c[inv]) ** 2).sum(axis=1).max()))


class CloudAccumulator:
    """Merges obstacle clouds into a voxel set and tells when the scene changed.

    ``add`` merges (a sensor sweeping a static scene); ``replace`` takes a cloud as the whole
    scene (a sensor that sees everything each frame, so removals show). ``change()`` is the
    fraction of voxels added or removed since the reference (the last ``accept()``), relative
    to the reference's size; ``changed`` compares it with ``threshold``. Points are optionally
    moved into the planning frame (``transform``) and cropped to ``bounds`` first.
    """

    def __init__(self, voxel: float, threshold: float = 0.05, bounds: tuple[np.ndarray, np.ndarray] | None = None,
                 transform: StaticTransform | None = None) -> None:
        if not (voxel > 0 and np.isfinite(voxel)):
            raise ValueError(f"voxel size must be a positive number, got {voxel}")
        if not threshold >= 0:
            raise ValueError(f"threshold must be >= 0, got {threshold}")
        self.voxel = float(voxel)
        self.threshold = float(threshold)
        self.bounds = bounds
        self.transform = transform
        self._keys = np.zeros(0, dtype=np.int64)  # sorted, unique
        self._ref = np.zeros(0, dtype=np.int64)

    def _prepare(self, points: np.ndarray) -> np.ndarray:
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        p = p[np.isfinite(p).all(axis=1)]
        if self.transform is not None:
            p = self.transform.apply(p)
        if self.bounds is not None:
            p = crop_to_bounds(p, *self.bounds)
        return np.unique(voxel_keys(p, self.voxel))

    def add(self, points: np.ndarray) -> bool:
        """Merge (N, 3) points; returns ``changed``."""
        self._keys = np.union1d(self._keys, self._prepare(points))
        return self.changed

    def replace(self, points: np.ndarray) -> bool:
        """Take (N, 3) points as the whole scene; returns ``changed``."""
        self._keys = self._prepare(points)
        return self.changed

    def change(self) -> float:
        """(voxels added + voxels removed) / max(reference voxels, 1) since the last accept()."""
        added = np.setdiff1d(self._keys, self._ref, assume_unique=True).size
        removed = np.setdiff1d(self._ref, self._keys, assume_unique=True).size
        return (added + removed) / max(self._ref.size, 1)

    @property
    def changed(self) -> bool:
        return self.change() > self.threshold

    def accept(self) -> None:
        """Make the current voxels the reference (e.g. after replanning or retraining on them)."""
        self._ref = self._keys.copy()

    def clear(self) -> None:
        self._keys = np.zeros(0, dtype=np.int64)

    def __len__(self) -> int:
        return int(self._keys.size)

    def points(self) -> np.ndarray:
        """(M, 3) centres of the occupied voxels."""
        return voxel_centers(self._keys, self.voxel)

    @property
    def spread(self) -> float:
        """Every point merged in lies within this of a voxel centre in ``points()``: half the
        voxel's diagonal. Obstacle balls at the centres need this much more radius to cover
        the balls at the original points."""
        return 0.5 * np.sqrt(3.0) * self.voxel


# --- joint states and times ----------------------------------------------------------------


def joint_positions(msg: Any, joint_names: list[str]) -> np.ndarray:
    """JointState -> (dof,) float64 positions ordered as ``joint_names``.

    Every robot joint must appear exactly once; ValueError for missing, duplicate or unknown
    names, len(position) != len(name), or non-finite positions.
    """
    try:
        names = [str(n) for n in msg.name]
        pos = np.asarray(msg.position, dtype=np.float64).reshape(-1)
    except (AttributeError, TypeError, ValueError) as e:
        raise ValueError(f"not a JointState: {e}") from None
    if len(pos) != len(names):
        raise ValueError(f"JointState has {len(names)} names but {len(pos)} positions")
    seen: dict[str, int] = {}
    dups = []
    for i, n in enumerate(names):
        if n in seen:
            dups.append(n)
        seen[n] = i
    if dups:
        raise ValueError(f"duplicate joint name(s): {', '.join(sorted(set(dups)))}")
    missing = [n for n in joint_names if n not in seen]
    extra = [n for n in names if n not in set(joint_names)]
    if missing or extra:
        parts = ([f"missing {missing}"] if missing else []) + ([f"unknown {extra}"] if extra else [])
        raise ValueError(f"joint names do not match the robot's {list(joint_names)}: {'; '.join(parts)}")
    out = pos[[seen[n] for n in joint_names]]
    if not np.isfinite(out).all():
        bad = [n for n, v in zip(joint_names, out) if not np.isfinite(v)]
        raise ValueError(f"non-finite position for joint(s) {', '.join(bad)}")
    return out


def joint_state_msg(joint_names: list[str], positions: np.ndarray, stamp: float | tuple[int, int] = 0.0,
                    factory: MsgFactory | None = None, frame_id: str = ""):
    """A sensor_msgs/JointState with names and (dof,) positions (velocity and effort empty)."""
    f = _factory(factory)
    return f.new("sensor_msgs/msg/JointState", header=header_msg(frame_id, stamp, f), name=list(joint_names),
                 position=f.float64s(positions))


def split_seconds(t: float | tuple[int, int]) -> tuple[int, int]:
    """Seconds (or (sec, nanosec)) -> (sec, nanosec) with 0 <= nanosec < 1e9."""
    if isinstance(t, tuple):
        sec, ns = int(t[0]), int(t[1])
    else:
        if not np.isfinite(t):
            raise ValueError(f"time must be finite, got {t}")
        total = int(round(float(t) * 1e9))
        sec, ns = divmod(total, 1_000_000_000)
    sec += ns // 1_000_000_000
    ns %= 1_000_000_000
    return sec, ns


def seconds(msg: Any) -> float:
    """builtin_interfaces Time or Duration -> float seconds."""
    return float(msg.sec) + float(msg.nanosec) * 1e-9


def time_msg(t: float | tuple[int, int], factory: MsgFactory | None = None):
    sec, ns = split_seconds(t)
    return _factory(factory).new("builtin_interfaces/msg/Time", sec=sec, nanosec=ns)


def duration_msg(t: float | tuple[int, int], factory: MsgFactory | None = None):
    sec, ns = split_seconds(t)
    return _factory(factory).new("builtin_interfaces/msg/Duration", sec=sec, nanosec=ns)


def header_msg(frame_id: str = "", stamp: float | tuple[int, int] = 0.0, factory: MsgFactory | None = None):
    f = _factory(factory)
    return f.new("std_msgs/msg/Header", stamp=time_msg(stamp, f), frame_id=str(frame_id))
