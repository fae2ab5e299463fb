"""A minimal, faithful stand-in for rclpy and the generated ROS 2 message modules, for tests without ROS.

``install(monkeypatch)`` puts fake ``rclpy`` (``rclpy.node``, ``rclpy.qos``, ``rclpy.serialization``,
``rclpy.exceptions``) and fake message packages (``sensor_msgs.msg``, ``ntrl_msgs.srv``, ...) into
``sys.modules`` through the given ``pytest.MonkeyPatch``, so they vanish again when it is undone.

Message classes are generated from the rosbags typestore that ``ntrl_ros.interfaces`` registers
(ROS 2 Jazzy's types plus ntrl_msgs) and behave like rosidl_generator_py's classes: keyword
constructors where every field has its ROS default (numbers 0, strings '', nested messages
default-constructed), validating setters (``isinstance`` checks, integer ranges, string and
sequence bounds; numpy integers are refused as rclpy refuses them), primitive sequences stored
as ``array.array`` (strings, bools and messages as lists), fixed numeric arrays as numpy arrays,
``__slots__`` (unknown attributes raise), constants as class attributes, services as a class
with ``Request`` and ``Response``. ``serialize_message`` returns CDR bytes (through rosbags),
which ``ntrl_ros.bag.RunBag`` writes as they are.

The fake ``Node`` records what a node creates so a test can drive its callbacks directly:
``publisher(node, topic).messages``, ``call(node, service, request)``, ``deliver(node, topic,
msg)``, ``node_timers(node)`` (each with ``fire()``) and ``logs(node, level)``. Parameters are
type-checked against their declared default like rclpy's (an override of another type raises
``InvalidParameterTypeException``); overrides come from ``FakeRos.parameters({...})``.
"""
from __future__ import annotations

import array
import contextlib
import enum
import math
import re
import sys
import types
from collections import UserList, UserString
from collections.abc import Callable, Iterator, Sequence, Set
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np
import pytest

from ntrl_ros.interfaces import typestore

#: the message packages installed by default: what the ntrl nodes import
PACKAGES = ("builtin_interfaces", "std_msgs", "geometry_msgs", "sensor_msgs", "nav_msgs", "trajectory_msgs",
            "ntrl_msgs")

# field defaults that .msg files set and rosbags' fielddefs do not keep
MSG_DEFAULTS: dict[str, dict[str, Any]] = {"geometry_msgs/msg/Quaternion": {"w": 1.0}}

_INT_RANGES = {"int8": (-(2**7), 2**7), "uint8": (0, 2**8), "int16": (-(2**15), 2**15), "uint16": (0, 2**16),
               "int32": (-(2**31), 2**31), "uint32": (0, 2**32), "int64": (-(2**63), 2**63), "uint64": (0, 2**64)}
_FLOAT_MAX = {"float32": 3.4028234663852886e38, "float64": 1.7976931348623157e308}
#: array.array type codes rclpy uses for sequences of numeric types
_TYPECODES = {"int8": "b", "uint8": "B", "int16": "h", "uint16": "H", "int32": "i", "uint32": "I", "int64": "q",
              "uint64": "Q", "float32": "f", "float64": "d"}
_NUMPY = {"int8": np.int8, "uint8": np.uint8, "int16": np.int16, "uint16": np.uint16, "int32": np.int32,
          "uint32": np.uint32, "int64": np.int64, "uint64": np.uint64, "float32": np.float32, "float64": np.float64}


# --- messages ----------------------------------------------------------------------------------


def _is_sequence(value: Any) -> bool:
    """What rosidl_generator_py accepts as a sequence value (numpy arrays are not Sequences)."""
    return (isinstance(value, (Sequence, Set, UserList)) and not isinstance(value, (str, UserString)))


@dataclass
class _Base:
    """A scalar field type: bool, byte, char, (u)intN, floatN, string (bound = max length, 0 = none)."""

    typename: str
    bound: int = 0

    def default(self) -> Any:
        t = self.typename
        if t == "bool":
            return False
        if t in ("string", "wstring"):
            return ""
        if t == "byte":
            return b"\x00"
        if t == "char":
            return "\x00"
        return 0.0 if t.startswith("float") else 0

    def ok(self, v: Any) -> bool:
        t = self.typename
        if t == "bool":
            return isinstance(v, bool)
        if t in ("string", "wstring"):
            return isinstance(v, str) and (self.bound == 0 or len(v) <= self.bound)
        if t == "byte":
            return isinstance(v, bytes) and len(v) == 1
        if t == "char":
            return isinstance(v, str) and len(v) == 1
        if t in _INT_RANGES:
            lo, hi = _INT_RANGES[t]
            return isinstance(v, int) and lo <= v < hi
        m = _FLOAT_MAX[t]
        return isinstance(v, float) and (math.isnan(v) or math.isinf(v) or -m <= v <= m)

    @property
    def typecode(self) -> str | None:
        return _TYPECODES.get(self.typename)


@dataclass
class _Nested:
    typename: str
    registry: MessageRegistry

    @property
    def cls(self) -> type:
        return self.registry.cls(self.typename)

    def default(self) -> Any:
        return self.cls()

    def ok(self, v: Any) -> bool:
        return isinstance(v, self.cls)


@dataclass
class _Field:
    """A data descriptor validating one field like rclpy's generated property setters."""

    name: str
    elem: _Base | _Nested
    kind: str = "scalar"  # scalar, sequence (n = bound, 0 = unbounded), array (n = length)
    n: int = 0
    default_value: Any = None

    @property
    def numeric(self) -> bool:
        return isinstance(self.elem, _Base) and self.elem.typecode is not None

    def default(self) -> Any:
        if self.kind == "scalar":
            return self.elem.default() if self.default_value is None else self.default_value
        if self.kind == "sequence":
            return array.array(self.elem.typecode, []) if self.numeric else []
        if self.numeric:
            return np.zeros(self.n, dtype=_NUMPY[self.elem.typename])
        return [self.elem.default() for _ in range(self.n)]

    def init(self, value: Any) -> Any:
        """What the generated __init__ does with a keyword argument before the setter sees it."""
        if self.kind == "sequence" and self.numeric:
            return array.array(self.elem.typecode, value)
        if self.kind == "array" and self.numeric:
            a = np.array(value, dtype=_NUMPY[self.elem.typename])
            assert a.shape == (self.n,), f"The '{self.name}' field must have {self.n} elements"
            return a
        return value

    def check(self, value: Any) -> Any:
        """The value to store, or AssertionError as rclpy raises it."""
        what = f"The '{self.name}' field"
        if self.kind == "scalar":
            assert self.elem.ok(value), f"{what} must be of type {self.elem.typename!r}, got {value!r}"
            return value
        if self.kind == "sequence" and self.numeric and isinstance(value, array.array):
            assert value.typecode == self.elem.typecode, \
                f"{what} array.array() must have the type code of {self.elem.typecode!r}"
            assert self.n == 0 or len(value) <= self.n, f"{what} holds at most {self.n} elements"
            return value
        if self.kind == "array" and self.numeric and isinstance(value, np.ndarray):
            assert value.dtype == _NUMPY[self.elem.typename], f"{what} numpy.ndarray() must have dtype {self.elem}"
            assert value.size == self.n, f"{what} numpy.ndarray() must have a size of {self.n}"
            return value
        assert _is_sequence(value) and all(self.elem.ok(v) for v in value), \
            f"{what} must be a set or sequence of {self.elem.typename!r}, got {type(value).__name__}"
        if self.kind == "sequence":
            assert self.n == 0 or len(value) <= self.n, f"{what} holds at most {self.n} elements"
            return array.array(self.elem.typecode, value) if self.numeric else value
        assert len(value) == self.n, f"{what} must have {self.n} elements"
        return np.array(value, dtype=_NUMPY[self.elem.typename]) if self.numeric else value

    def __get__(self, obj: Any, owner: type | None = None) -> Any:
        if obj is None:
            return self
        return getattr(obj, "_" + self.name)

    def __set__(self, obj: Any, value: Any) -> None:
        setattr(obj, "_" + self.name, self.check(value))


class FakeMessage:
    """Base of the generated message classes."""

    __slots__ = ()
    _ros_type: ClassVar[str]
    _ros_fields: ClassVar[dict[str, _Field]]

    def __init__(self, **kwargs: Any) -> None:
        bad = sorted(k for k in kwargs if k not in self._ros_fields)
        assert not bad, f"Invalid arguments passed to constructor: {', '.join(bad)}"
        for name, f in self._ros_fields.items():
            setattr(self, name, f.init(kwargs[name]) if name in kwargs else f.default())

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return False
        for name in self._ros_fields:
            a, b = getattr(self, name), getattr(other, name)
            if isinstance(a, np.ndarray):
                if not np.array_equal(a, b):
                    return False
            elif a != b:
                return False
        return True

    __hash__ = None  # type: ignore[assignment]  # like rclpy's: mutable, compared by value

    def __repr__(self) -> str:
        inner = ", ".join(f"{k}={getattr(self, k)!r}" for k in self._ros_fields)
        return f"{self._ros_type.replace('/', '.')}({inner})"

    @classmethod
    def get_fields_and_field_types(cls) -> dict[str, str]:
        return {k: f.elem.typename for k, f in cls._ros_fields.items()}


class MessageRegistry:
    """One class per ROS type name, built on first use from the rosbags typestore."""

    def __init__(self) -> None:
        self.store = typestore()
        self._classes: dict[str, type] = {}

    def cls(self, name: str) -> type:
        c = self._classes.get(name)
        if c is None:
            c = self._classes[name] = self._build(name)
        return c

    def _elem(self, node: Any, arg: Any) -> _Base | _Nested:
        if int(node) == 1:  # BASE: (typename, string bound)
            return _Base(arg[0], int(arg[1] or 0))
        if int(node) == 2:  # NAME: a nested message
            return _Nested(arg, self)
        raise TypeError(f"unexpected field node {node}")

    def _build(self, name: str) -> type:
        if name not in self.store.fielddefs:
            raise AttributeError(f"no message type {name}")
        consts, defs = self.store.fielddefs[name][:2]
        fields: dict[str, _Field] = {}
        for fname, (node, arg) in defs:
            kind = int(node)  # rosbags' Nodetype: 1 BASE, 2 NAME, 3 ARRAY, 4 SEQUENCE
            if kind in (1, 2):
                f = _Field(fname, self._elem(node, arg))
            else:
                (sub_node, sub_arg), n = arg
                f = _Field(fname, self._elem(sub_node, sub_arg), "array" if kind == 3 else "sequence", int(n or 0))
            f.default_value = MSG_DEFAULTS.get(name, {}).get(fname)
            fields[fname] = f
        ns: dict[str, Any] = {"__slots__": tuple("_" + k for k in fields), "_ros_type": name, "_ros_fields": fields,
                              "__module__": ".".join(name.split("/")[:2])}
        ns.update(fields)
        ns.update({c[0]: c[2] for c in consts})
        return type(name.rsplit("/", 1)[1], (FakeMessage,), ns)

    def service(self, name: str) -> type:
        """pkg/srv/S -> a class S with S.Request and S.Response (rosidl's service class)."""
        cname = name.rsplit("/", 1)[1]
        return type(cname, (), {"Request": self.cls(f"{name}_Request"), "Response": self.cls(f"{name}_Response"),
                                "__module__": ".".join(name.split("/")[:2])})


def _package_module(registry: MessageRegistry, pkg: str, kind: str) -> types.ModuleType:
    """pkg.msg / pkg.srv whose attributes are built on first access (PEP 562 module __getattr__)."""
    mod = types.ModuleType(f"{pkg}.{kind}", f"fake generated ROS 2 {kind} module of {pkg}")

    def __getattr__(attr: str) -> Any:
        full = f"{pkg}/{kind}/{attr}"
        if kind == "srv":
            if f"{full}_Request" not in registry.store.fielddefs:
                raise AttributeError(f"module {mod.__name__!r} has no attribute {attr!r}")
            value = registry.service(full)
        elif full in registry.store.fielddefs:
            value = registry.cls(full)
        else:
            raise AttributeError(f"module {mod.__name__!r} has no attribute {attr!r}")
        setattr(mod, attr, value)
        return value

    mod.__getattr__ = __getattr__  # type: ignore[method-assign]
    return mod


def to_rosbags(msg: FakeMessage) -> Any:
    """A fake message -> the rosbags dataclass of the same type (numpy arrays for primitive sequences)."""
    store = typestore()
    out: dict[str, Any] = {}
    for name, f in msg._ros_fields.items():
        v = getattr(msg, name)
        if isinstance(f.elem, _Nested):
            out[name] = to_rosbags(v) if f.kind == "scalar" else [to_rosbags(x) for x in v]
            continue
        t = f.elem.typename
        if f.kind == "scalar":
            out[name] = v[0] if t == "byte" else ord(v) if t == "char" else v
        elif t in ("string", "wstring"):
            out[name] = list(v)
        elif t == "bool":
            out[name] = np.array(list(v), dtype=bool)
        elif t == "byte":
            out[name] = np.frombuffer(b"".join(v), dtype=np.uint8).copy()
        elif t == "char":
            out[name] = np.array([ord(c) for c in v], dtype=np.uint8)
        else:
            out[name] = np.asarray(v, dtype=_NUMPY[t])
    return store.types[msg._ros_type](**out)


def from_rosbags(obj: Any, registry: MessageRegistry) -> FakeMessage:
    """A rosbags message -> the fake class of its type (the inverse of to_rosbags)."""
    cls = registry.cls(obj.__msgtype__)
    kw: dict[str, Any] = {}
    for name, f in cls._ros_fields.items():
        v = getattr(obj, name)
        if isinstance(f.elem, _Nested):
            kw[name] = from_rosbags(v, registry) if f.kind == "scalar" else [from_rosbags(x, registry) for x in v]
            continue
        t = f.elem.typename
        if f.kind == "scalar":
            kw[name] = bytes([v]) if t == "byte" else chr(v) if t == "char" else type(f.elem.default())(v)
        elif t in ("string", "wstring"):
            kw[name] = list(v)
        elif t == "bool":
            kw[name] = [bool(x) for x in v]
        elif t == "byte":
            kw[name] = [bytes([int(x)]) for x in v]
        elif t == "char":
            kw[name] = [chr(int(x)) for x in v]
        else:
            kw[name] = np.asarray(v) if f.kind == "array" else np.asarray(v).tolist()
    return cls(**kw)


# --- rclpy ---------------------------------------------------------------------------------------


class ParameterType(enum.IntEnum):
    """rclpy.parameter.Parameter.Type (rcl_interfaces/ParameterType numbers)."""

    NOT_SET = 0
    BOOL = 1
    INTEGER = 2
    DOUBLE = 3
    STRING = 4
    BYTE_ARRAY = 5
    BOOL_ARRAY = 6
    INTEGER_ARRAY = 7
    DOUBLE_ARRAY = 8
    STRING_ARRAY = 9

    @classmethod
    def from_parameter_value(cls, v: Any) -> ParameterType:
        """rclpy's inference, in its order (so an empty list is a BYTE_ARRAY, as in rclpy)."""
        if v is None:
            return cls.NOT_SET
        if isinstance(v, bool):
            return cls.BOOL
        if isinstance(v, int):
            return cls.INTEGER
        if isinstance(v, float):
            return cls.DOUBLE
        if isinstance(v, str):
            return cls.STRING
        if isinstance(v, (list, tuple, array.array)):
            for t, k in ((cls.BYTE_ARRAY, bytes), (cls.BOOL_ARRAY, bool), (cls.INTEGER_ARRAY, int),
                         (cls.DOUBLE_ARRAY, float), (cls.STRING_ARRAY, str)):
                if all(isinstance(x, k) for x in v):
                    return t
        elif isinstance(v, bytes):
            return cls.BYTE_ARRAY
        raise TypeError(f"The given value is not one of the allowed types '{v}'.")


@dataclass
class Parameter:
    name: str
    type_: ParameterType
    value: Any


class ParameterAlreadyDeclaredException(Exception):
    pass


class ParameterNotDeclaredException(Exception):
    pass


class InvalidParameterTypeException(Exception):
    def __init__(self, parameter: Parameter, expected: str) -> None:
        super().__init__(f"Trying to set parameter '{parameter.name}' to '{parameter.value!r}' of type "
                         f"'{parameter.type_.name}', expecting type '{expected}'")


class InvalidTopicNameException(ValueError):
    pass


class ReliabilityPolicy(enum.IntEnum):
    SYSTEM_DEFAULT = 0
    RELIABLE = 1
    BEST_EFFORT = 2


class HistoryPolicy(enum.IntEnum):
    SYSTEM_DEFAULT = 0
    KEEP_LAST = 1
    KEEP_ALL = 2


class DurabilityPolicy(enum.IntEnum):
    SYSTEM_DEFAULT = 0
    TRANSIENT_LOCAL = 1
    VOLATILE = 2


@dataclass
class QoSProfile:
    depth: int | None = None
    reliability: ReliabilityPolicy = ReliabilityPolicy.RELIABLE
    history: HistoryPolicy = HistoryPolicy.KEEP_LAST
    durability: DurabilityPolicy = DurabilityPolicy.VOLATILE

    def __post_init__(self) -> None:
        if self.depth is None and self.history == HistoryPolicy.KEEP_LAST:
            raise ValueError("A QoSProfile with KEEP_LAST history needs a depth")
        if self.depth is not None and (not isinstance(self.depth, int) or self.depth < 0):
            raise ValueError(f"QoS depth must be a non-negative int, got {self.depth!r}")


QOS_SENSOR_DATA = QoSProfile(depth=5, reliability=ReliabilityPolicy.BEST_EFFORT, history=HistoryPolicy.KEEP_LAST)


def _qos(qos: Any) -> QoSProfile:
    if isinstance(qos, QoSProfile):
        return qos
    if isinstance(qos, int) and not isinstance(qos, bool):
        return QoSProfile(depth=qos)
    raise TypeError(f"Expected QoSProfile or int, but received {type(qos)!r}")


_NAME_TOKEN = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


def check_topic_name(name: str) -> None:
    """The basic ROS 2 topic/service name rules: tokens of [A-Za-z0-9_] not starting with a digit,
    '~' only as the first token, no empty tokens, no trailing '/'."""
    if not isinstance(name, str) or not name:
        raise InvalidTopicNameException(f"topic name must be a non-empty string, got {name!r}")
    tokens = name.lstrip("/").split("/")
    if tokens and tokens[0] == "~":
        tokens = tokens[1:]
    if name.endswith("/") or not tokens or not all(_NAME_TOKEN.match(t) for t in tokens):
        raise InvalidTopicNameException(f"invalid topic name {name!r}")


@dataclass
class FakePublisher:
    msg_type: type
    topic: str
    qos: QoSProfile
    messages: list = field(default_factory=list)

    def publish(self, msg: Any) -> None:
        if not isinstance(msg, self.msg_type):  # rclpy refuses another type with a TypeError
            raise TypeError(f"Expected {self.msg_type}, got {type(msg)}")
        self.messages.append(msg)


@dataclass
class FakeSubscription:
    msg_type: type
    topic: str
    callback: Callable[[Any], None]
    qos: QoSProfile


@dataclass
class FakeService:
    srv_type: type
    name: str
    callback: Callable[[Any, Any], Any]


@dataclass
class FakeTimer:
    period: float
    callback: Callable[[], None]
    cancelled: bool = False
    fired: int = 0

    @property
    def timer_period_ns(self) -> int:
        return int(self.period * 1e9)

    def fire(self) -> None:
        """What the executor does when the timer is due."""
        assert not self.cancelled, "a cancelled timer does not fire"
        self.fired += 1
        self.callback()

    def cancel(self) -> None:
        self.cancelled = True


class FakeLogger:
    """Records (level, message); the levels of rclpy's RcutilsLogger."""

    def __init__(self, name: str) -> None:
        self.name = name
        self.records: list[tuple[str, str]] = []

    def _log(self, level: str, message: str, **kwargs: Any) -> bool:
        if not isinstance(message, str):  # rclpy passes it to C as a std::string
            raise TypeError(f"log message must be a str, got {type(message)}")
        self.records.append((level, message))
        return True

    def debug(self, message: str, **kw: Any) -> bool:
        return self._log("debug", message, **kw)

    def info(self, message: str, **kw: Any) -> bool:
        return self._log("info", message, **kw)

    def warning(self, message: str, **kw: Any) -> bool:
        return self._log("warning", message, **kw)

    warn = warning  # rclpy's deprecated alias

    def error(self, message: str, **kw: Any) -> bool:
        return self._log("error", message, **kw)

    def fatal(self, message: str, **kw: Any) -> bool:
        return self._log("fatal", message, **kw)


class Node:
    """rclpy.node.Node: parameters, publishers, subscriptions, services, timers, a logger."""

    #: parameter overrides every new node sees (what --ros-args -p / a params file gives); see FakeRos.parameters
    overrides: ClassVar[dict[str, Any]] = {}

    def __init__(self, node_name: str, *, namespace: str | None = None, **kwargs: Any) -> None:
        if not _NAME_TOKEN.match(node_name):
            raise ValueError(f"invalid node name {node_name!r}")
        self._fake_name = node_name
        self._fake_overrides = dict(Node.overrides)
        self._fake_parameters: dict[str, Parameter] = {}
        self._fake_publishers: list[FakePublisher] = []
        self._fake_subscriptions: list[FakeSubscription] = []
        self._fake_services: list[FakeService] = []
        self._fake_timers: list[FakeTimer] = []
        self._fake_logger = FakeLogger(node_name)
        self._fake_destroyed = False

    def get_name(self) -> str:
        return self._fake_name

    def get_logger(self) -> FakeLogger:
        return self._fake_logger

    # parameters: statically typed by the default, as rclpy does unless dynamic_typing is set
    def declare_parameter(self, name: str, value: Any = None, descriptor: Any = None,
                          ignore_override: bool = False) -> Parameter:
        if name in self._fake_parameters:
            raise ParameterAlreadyDeclaredException(f"parameter {name!r} has already been declared")
        declared = ParameterType.from_parameter_value(value)
        if not ignore_override and name in self._fake_overrides:
            value = self._fake_overrides[name]
            got = ParameterType.from_parameter_value(value)
            if declared != ParameterType.NOT_SET and got != declared:
                raise InvalidParameterTypeException(Parameter(name, got, value), declared.name)
        p = Parameter(name, ParameterType.from_parameter_value(value), value)
        self._fake_parameters[name] = p
        return p

    def has_parameter(self, name: str) -> bool:
        return name in self._fake_parameters

    def get_parameter(self, name: str) -> Parameter:
        if name not in self._fake_parameters:
            raise ParameterNotDeclaredException(f"parameter {name!r} is not declared")
        return self._fake_parameters[name]

    # entities
    def create_publisher(self, msg_type: type, topic: str, qos_profile: Any, **kwargs: Any) -> FakePublisher:
        check_topic_name(topic)
        p = FakePublisher(msg_type, topic, _qos(qos_profile))
        self._fake_publishers.append(p)
        return p

    def create_subscription(self, msg_type: type, topic: str, callback: Callable[[Any], None], qos_profile: Any,
                            **kwargs: Any) -> FakeSubscription:
        check_topic_name(topic)
        s = FakeSubscription(msg_type, topic, callback, _qos(qos_profile))
        self._fake_subscriptions.append(s)
        return s

    def create_service(self, srv_type: type, srv_name: str, callback: Callable[[Any, Any], Any],
                       **kwargs: Any) -> FakeService:
        check_topic_name(srv_name)
        assert hasattr(srv_type, "Request") and hasattr(srv_type, "Response"), f"{srv_type} is not a service type"
        s = FakeService(srv_type, srv_name, callback)
        self._fake_services.append(s)
        return s

    def create_timer(self, timer_period_sec: float, callback: Callable[[], None], **kwargs: Any) -> FakeTimer:
        period = float(timer_period_sec)
        if not period >= 0:
            raise ValueError(f"timer period must be >= 0, got {timer_period_sec}")
        t = FakeTimer(period, callback)
        self._fake_timers.append(t)
        return t

    # read-only like rclpy's properties (a node that assigns to them fails on ROS too)
    @property
    def publishers(self) -> list[FakePublisher]:
        return list(self._fake_publishers)

    @property
    def subscriptions(self) -> list[FakeSubscription]:
        return list(self._fake_subscriptions)

    @property
    def services(self) -> list[FakeService]:
        return list(self._fake_services)

    @property
    def timers(self) -> list[FakeTimer]:
        return list(self._fake_timers)

    def destroy_node(self) -> None:
        for t in self._fake_timers:
            t.cancel()
        self._fake_destroyed = True


def serialize_message(msg: Any) -> bytes:
    """rclpy.serialization.serialize_message: CDR bytes (little endian, with the encapsulation header)."""
    if not isinstance(msg, FakeMessage):
        raise TypeError(f"cannot serialize {type(msg)}: not a ROS message")
    return bytes(typestore().serialize_cdr(to_rosbags(msg), msg._ros_type))


def _deserializer(registry: MessageRegistry) -> Callable[[bytes, type], Any]:
    def deserialize_message(serialized_message: bytes, message_type: type) -> Any:
        obj = typestore().deserialize_cdr(bytes(serialized_message), message_type._ros_type)
        return from_rosbags(obj, registry)

    return deserialize_message


# --- installing -----------------------------------------------------------------------------------


@dataclass
class FakeRos:
    """What install() put into sys.modules, plus the knobs and records tests use."""

    registry: MessageRegistry
    modules: dict[str, types.ModuleType]
    #: rclpy's top-level calls: ("init", args), ("spin", node), ("shutdown",), ("try_shutdown",)
    calls: list[tuple] = field(default_factory=list)
    #: what the fake rclpy.spin raises (None: return at once, as when the context shuts down)
    spin_raises: BaseException | type[BaseException] | None = KeyboardInterrupt

    @property
    def rclpy(self) -> types.ModuleType:
        return self.modules["rclpy"]

    def msg(self, name: str) -> type:
        """A message class by ROS name: 'sensor_msgs/msg/PointCloud2' (or a service's 'pkg/srv/S')."""
        if "/srv/" in name and not name.endswith(("_Request", "_Response")):
            return getattr(self.modules[name.rsplit("/", 1)[0].replace("/", ".")], name.rsplit("/", 1)[1])
        return self.registry.cls(name)

    @contextlib.contextmanager
    def parameters(self, overrides: dict[str, Any]) -> Iterator[None]:
        """Nodes constructed inside see these parameter overrides."""
        old = Node.overrides
        Node.overrides = dict(overrides)
        try:
            yield
        finally:
            Node.overrides = old


def install(monkeypatch: pytest.MonkeyPatch, packages: tuple[str, ...] = PACKAGES) -> FakeRos:
    """Put fake rclpy and the message packages into sys.modules (undone with monkeypatch)."""
    registry = MessageRegistry()
    mods: dict[str, types.ModuleType] = {}
    ros = FakeRos(registry, mods)

    def module(name: str, package: bool = False, **attrs: Any) -> types.ModuleType:
        m = types.ModuleType(name, f"fake {name} (tests/fake_ros.py)")
        if package:
            m.__path__ = []  # type: ignore[attr-defined]  # a package: submodules import
        m.__dict__.update(attrs)
        mods[name] = m
        return m

    def init(args: list[str] | None = None, **kwargs: Any) -> None:
        ros.calls.append(("init", args))

    def spin(node: Any, executor: Any = None) -> None:
        ros.calls.append(("spin", node))
        if ros.spin_raises is not None:
            raise ros.spin_raises

    def shutdown(**kwargs: Any) -> None:
        ros.calls.append(("shutdown",))

    def try_shutdown(**kwargs: Any) -> None:
        ros.calls.append(("try_shutdown",))

    def ok(**kwargs: Any) -> bool:
        inits = sum(c[0] == "init" for c in ros.calls)
        downs = sum(c[0] in ("shutdown", "try_shutdown") for c in ros.calls)
        return inits > downs

    rclpy = module("rclpy", package=True, init=init, spin=spin, shutdown=shutdown, try_shutdown=try_shutdown, ok=ok)
    rclpy.node = module("rclpy.node", Node=Node)
    rclpy.qos = module("rclpy.qos", QoSProfile=QoSProfile, ReliabilityPolicy=ReliabilityPolicy,
                       HistoryPolicy=HistoryPolicy, DurabilityPolicy=DurabilityPolicy,
                       qos_profile_sensor_data=QOS_SENSOR_DATA)
    rclpy.serialization = module("rclpy.serialization", serialize_message=serialize_message,
                                 deserialize_message=_deserializer(registry))
    rclpy.parameter = module("rclpy.parameter", Parameter=Parameter)
    rclpy.exceptions = module("rclpy.exceptions", ParameterAlreadyDeclaredException=ParameterAlreadyDeclaredException,
                              ParameterNotDeclaredException=ParameterNotDeclaredException,
                              InvalidParameterTypeException=InvalidParameterTypeException,
                              InvalidTopicNameException=InvalidTopicNameException)
    for pkg in packages:
        parent = module(pkg, package=True)
        for kind in ("msg", "srv"):
            if any(n.startswith(f"{pkg}/{kind}/") for n in registry.store.fielddefs):
                child = mods[f"{pkg}.{kind}"] = _package_module(registry, pkg, kind)
                setattr(parent, kind, child)
    for name, m in mods.items():  # over a real ROS install too, until monkeypatch is undone
        monkeypatch.setitem(sys.modules, name, m)
    return ros


# --- driving a node -------------------------------------------------------------------------------


def _one(items: list, what: str) -> Any:
    assert len(items) == 1, f"expected one {what}, found {len(items)}"
    return items[0]


def publisher(node: Node, topic: str) -> FakePublisher:
    return _one([p for p in node._fake_publishers if p.topic == topic], f"publisher on {topic}")


def subscription(node: Node, topic: str) -> FakeSubscription:
    return _one([s for s in node._fake_subscriptions if s.topic == topic], f"subscription to {topic}")


def service(node: Node, name: str) -> FakeService:
    return _one([s for s in node._fake_services if s.name == name], f"service {name}")


def node_timers(node: Node) -> list[FakeTimer]:
    return list(node._fake_timers)


def call(node: Node, name: str, request: Any) -> Any:
    """What the executor does for one service request: a fresh Response, the callback, a type check."""
    assert not node._fake_destroyed, "the node is destroyed"
    s = service(node, name)
    assert isinstance(request, s.srv_type.Request), f"{type(request)} is not a {s.srv_type.__name__} request"
    response = s.callback(request, s.srv_type.Response())
    if not isinstance(response, s.srv_type.Response):  # rclpy cannot send anything else
        raise TypeError(f"service callback returned {type(response)}, not a {s.srv_type.__name__} response")
    return response


def deliver(node: Node, topic: str, msg: Any) -> None:
    """What the executor does with one message arriving on topic."""
    assert not node._fake_destroyed, "the node is destroyed"
    s = subscription(node, topic)
    assert isinstance(msg, s.msg_type), f"{type(msg)} is not a {s.msg_type.__name__}"
    s.callback(msg)


def logs(node: Node, level: str | None = None) -> list[str]:
    """Messages node logged (at level, or all as 'level: message')."""
    recs = node.get_logger().records
    if level is None:
        return [f"{lv}: {m}" for lv, m in recs]
    return [m for lv, m in recs if lv == level]
