"""The ntrl_msgs interface definitions (msg_defs/), registered with rosbags, ROS-free.

The .msg/.srv files are the single source of truth: this module parses those very files, so
code that records bags or builds messages without ROS uses the exact types a Jazzy machine
generates. rosbags has no .srv parser, so a service is split at ``---`` into its request and
response halves, registered under the names rosidl gives them (``ntrl_msgs/srv/PlanPath_Request``,
``..._Response``). Bags should hold PlanEvent (a .msg), never the srv halves: rosbags' AnyReader
rejects srv-named types.

``msg_class(name)`` gives a message class by ROS name from either backend: rosbags' dataclasses
(always available) or, with ``backend="rclpy"``, the generated Python classes of a sourced ROS
workspace. Both take every field as a keyword argument.
"""
from __future__ import annotations

import functools
import importlib
import os
import sys
from pathlib import Path

PACKAGE = "ntrl_msgs"
MESSAGES = ("PlanEvent", "TrainingStatus")
SERVICES = ("PlanPath",)


class InterfaceError(RuntimeError):
    """The ntrl_msgs definitions cannot be found or parsed."""


def _candidate_dirs() -> list[Path]:
    """Where msg/ and srv/ may live, most specific first."""
    dirs: list[Path] = []
    env = os.environ.get("NTRL_MSGS_DIR")
    if env:
        dirs.append(Path(env))
    dirs.append(Path(__file__).resolve().parent.parent / "msg_defs")  # source checkout
    # installed by colcon: rosidl copies the definitions to share/ntrl_msgs/{msg,srv}
    for prefix in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep):
        if prefix:
            dirs.append(Path(prefix) / "share" / PACKAGE)
    dirs.append(Path(sys.prefix) / "share" / PACKAGE)
    dirs.append(Path(sys.prefix) / "share" / "ntrl_ros" / "msg_defs")
    return dirs


def definitions_dir() -> Path:
    """The first directory holding every ntrl_msgs definition file."""
    want = [f"msg/{m}.msg" for m in MESSAGES] + [f"srv/{s}.srv" for s in SERVICES]
    for d in _candidate_dirs():
        if all((d / w).is_file() for w in want):
            return d
    raise InterfaceError(f"ntrl_msgs definitions not found (looked in {', '.join(map(str, _candidate_dirs()))})")


def split_srv(text: str) -> tuple[str, str]:
    """.srv text -> (request, response) .msg texts; the separator is a line holding only ``---``."""
    lines = text.splitlines()
    seps = [i for i, line in enumerate(lines) if line.strip() == "---"]
    if len(seps) != 1:
        raise InterfaceError(f"a .srv needs exactly one '---' line, found {len(seps)}")
    i = seps[0]
    return "\n".join(lines[:i]) + "\n", "\n".join(lines[i + 1:]) + "\n"


def definition_texts() -> dict[str, str]:
    """ROS type name -> .msg text, for every ntrl_msgs type (srv halves included)."""
    d = definitions_dir()
    out = {f"{PACKAGE}/msg/{m}": (d / "msg" / f"{m}.msg").read_text() for m in MESSAGES}
    for s in SERVICES:
        req, resp = split_srv((d / "srv" / f"{s}.srv").read_text())
        out[f"{PACKAGE}/srv/{s}_Request"] = req
        out[f"{PACKAGE}/srv/{s}_Response"] = resp
    return out


@functools.lru_cache(maxsize=1)
def typestore():
    """A rosbags Typestore (ROS 2 Jazzy) with the ntrl_msgs types registered; cached."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    types: dict = {}
    for name, text in definition_texts().items():
        try:
            parsed = get_types_from_msg(text, name)
        except Exception as e:  # rosbags raises its own parse errors; name the file
            raise InterfaceError(f"cannot parse {name}: {e}") from e
        # rosbags normalises every name to pkg/msg/T (pkg/srv/T becomes pkg/srv/msg/T): register
        # the srv halves under rosidl's own name instead, which is what the tests and nodes use
        (types[name],) = parsed.values()  # one type per text
    store.register(types)
    return store


def normalize_name(name: str) -> str:
    """'sensor_msgs/PointCloud2' or 'sensor_msgs/msg/PointCloud2' -> 'sensor_msgs/msg/PointCloud2'."""
    parts = name.split("/")
    if len(parts) == 2:
        return f"{parts[0]}/msg/{parts[1]}"
    if len(parts) == 3:
        return name
    raise ValueError(f"not a ROS type name: {name!r}")


def msg_class(name: str, backend: str = "rosbags") -> type:
    """The message class for ROS type ``name`` from ``backend`` ("rosbags" or "rclpy").

    "rclpy" imports the generated module (``pkg.msg`` / ``pkg.srv``) of a sourced workspace;
    a service half ``pkg/srv/S_Request`` maps to ``pkg.srv.S.Request``.
    """
    full = normalize_name(name)
    if backend == "rosbags":
        try:
            return typestore().types[full]
        except KeyError:
            raise InterfaceError(f"unknown message type {full}") from None
    if backend == "rclpy":
        pkg, kind, typ = full.split("/")
        mod = importlib.import_module(f"{pkg}.{kind}")
        if kind == "srv" and typ.endswith(("_Request", "_Response")):
            srv, half = typ.rsplit("_", 1)
            return getattr(getattr(mod, srv), half)
        return getattr(mod, typ)
    raise ValueError(f"unknown backend {backend!r} (rosbags or rclpy)")


def constants(name: str) -> dict[str, int | float | str]:
    """The constants a type defines, as parsed by rosbags: {NAME: value}."""
    store = typestore()
    consts, _fields = store.fielddefs[normalize_name(name)][:2]
    return {c[0]: c[2] for c in consts}


def field_names(name: str) -> list[str]:
    """The field names of a type, in definition order."""
    store = typestore()
    return [f[0] for f in store.fielddefs[normalize_name(name)][1]]


class MsgFactory:
    """Builds messages by ROS type name for one backend, hiding the two backends' differences.

    rosbags' classes are dataclasses that need every field and numpy arrays for primitive
    sequences; rclpy's classes default missing fields and want array.array / lists. ``new``
    fills unspecified fields with ROS defaults (zeros, empty strings and sequences, nested
    default messages), so ``f.new("builtin_interfaces/msg/Time", sec=3)`` works on both.
    """

    def __init__(self, backend: str = "rosbags") -> None:
        if backend not in ("rosbags", "rclpy"):
            raise ValueError(f"unknown backend {backend!r} (rosbags or rclpy)")
        self.backend = backend
        self._cache: dict[str, type] = {}

    def cls(self, name: str) -> type:
        full = normalize_name(name)
        c = self._cache.get(full)
        if c is None:
            c = self._cache[full] = msg_class(full, self.backend)
        return c

    def new(self, msgtype: str, /, **fields):
        """A message of type ``msgtype``; unspecified fields take ROS defaults."""
        if self.backend == "rclpy":
            return self.cls(msgtype)(**fields)
        full = normalize_name(msgtype)
        defs = typestore().fielddefs[full][1]
        for fname, (node, arg) in defs:
            if fname not in fields:
                fields[fname] = self._default(node, arg)
        return self.cls(full)(**fields)

    def _default(self, node, arg):
        import numpy as np

        kind = int(node)  # rosbags' Nodetype: 1 BASE, 2 NAME, 3 ARRAY, 4 SEQUENCE
        if kind == 1:  # BASE: (typename, string bound)
            return _BASE_DEFAULTS.get(arg[0], 0)
        if kind == 2:  # NAME: a nested message
            return self.new(arg)
        sub, n = arg
        if int(sub[0]) == 1 and sub[1][0] != "string":  # primitive arrays are numpy in rosbags
            dt = _NUMPY_DTYPES[sub[1][0]]
            return np.zeros(n if kind == 3 else 0, dtype=dt)
        if kind == 3:  # fixed ARRAY of strings or messages
            return [self._default(*sub) for _ in range(n)]
        return []

    def float64s(self, values):
        """A float64[] field value from any (N,) array-like."""
        import array

        import numpy as np

        a = np.ascontiguousarray(values, dtype=np.float64).reshape(-1)
        return a if self.backend == "rosbags" else array.array("d", a.tobytes())

    def uint8s(self, buf):
        """A uint8[] field value from bytes-like data (no per-element Python work)."""
        import array

        import numpy as np

        if self.backend == "rosbags":
            if isinstance(buf, np.ndarray):
                return np.ascontiguousarray(buf, dtype=np.uint8).reshape(-1)
            return np.frombuffer(bytearray(buf), dtype=np.uint8)  # bytearray: writable, one copy
        return array.array("B", bytes(buf))


_BASE_DEFAULTS: dict = {"bool": False, "string": "", "float32": 0.0, "float64": 0.0}
_NUMPY_DTYPES = {"bool": "bool", "byte": "uint8", "char": "uint8", "int8": "int8", "uint8": "uint8",
                 "int16": "int16", "uint16": "uint16", "int32": "int32", "uint32": "uint32",
                 "int64": "int64", "uint64": "uint64", "float32": "float32", "float64": "float64"}
