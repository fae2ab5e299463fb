"""The PlanPath service logic, ROS-free: request message in, response message out, never raises.

``PlanService.handle`` checks the request, plans with an ntrl_core planner, re-validates the
whole path against the exact geometry, time-parameterises it under joint velocity (and
optionally acceleration) limits and returns a trajectory_msgs/JointTrajectory in scene units.
Messages are duck-typed on the way in (rclpy or rosbags request objects) and built through an
``interfaces.MsgFactory`` on the way out. Error codes are ntrl_msgs/srv/PlanPath's constants
(MoveItErrorCodes numbers where MoveIt has the same name); see ``ErrorCode``.
"""
from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from ntrl_core.planners.base import Planner
from ntrl_core.run import PLANNERS
from ntrl_core.validate import validate_path

from .conversions import (
    crop_to_bounds,
    duration_msg,
    joint_positions,
    pointcloud2_to_xyz,
    voxel_downsample_with_spread,
)
from .interfaces import MsgFactory

RESPONSE_TYPE = "ntrl_msgs/srv/PlanPath_Response"
EVENT_TYPE = "ntrl_msgs/msg/PlanEvent"


class ErrorCode:
    """PlanPath_Response error codes; tests check each against srv/PlanPath.srv."""

    SUCCESS = 1
    PLANNING_FAILED = -1  # the planner found no path (or raised)
    INVALID_MOTION_PLAN = -2  # a path came back but failed re-validation / endpoint checks
    TIMED_OUT = -6  # no path within allowed_planning_time (or found only after it)
    START_STATE_IN_COLLISION = -10
    GOAL_IN_COLLISION = -12
    INVALID_GOAL_CONSTRAINTS = -16  # goal JointState malformed: names, sizes, NaN
    INVALID_ROBOT_STATE = -17  # start JointState malformed: names, sizes, NaN
    START_STATE_INVALID = -26  # start outside the joint limits / scene bounds
    GOAL_STATE_INVALID = -27  # goal outside the joint limits / scene bounds
    NO_MODEL = -100  # no trained run loaded (or the planner needs a field it lacks)
    UNKNOWN_PLANNER = -101
    INVALID_OBSTACLES = -102  # obstacles cloud malformed
    INVALID_REQUEST = -103  # other malformed fields (e.g. negative allowed_planning_time)

    @classmethod
    def names(cls) -> dict[str, int]:
        return {k: v for k, v in vars(cls).items() if k.isupper()}


class _Reject(Exception):
    """Internal: a request refused with a code and a message."""

    def __init__(self, code: int, message: str) -> None:
        super().__init__(message)
        self.code = code
        self.message = message


@dataclass
class PlanServiceConfig:
    default_planner: str = "fallback"
    #: seconds when the request says 0
    default_planning_time: float = 5.0
    #: per-joint velocity limit, scene units per second (scalar = every joint)
    max_velocity: float | tuple[float, ...] = 0.5
    #: per-joint acceleration limit (scene units / s^2); None = constant velocity per segment
    max_acceleration: float | tuple[float, ...] | None = None
    #: smallest clearance (unit lengths) counted as free, for start/goal checks and validation
    min_clearance: float = 1e-6
    #: the planner is told this fraction of allowed_planning_time: the rest is headroom for what
    #: planners spend past their limit (fallback's backup gets a minimum slice) and for validation
    planner_time_fraction: float = 0.8
    #: a plan found this much after allowed_planning_time still counts (scheduling jitter)
    time_grace_s: float = 0.05
    #: endpoints of the planner's path must match start/goal within this (unit lengths)
    endpoint_tol: float = 1e-6
    #: smallest time between trajectory points, seconds (keeps time_from_start strictly increasing)
    min_segment_time: float = 1e-3
    frame_id: str = ""
    #: plan around obstacle clouds (the request's, else the latest given to set_obstacles) on
    #: top of the trained scene; False: clouds are only passed to on_obstacles
    use_obstacles: bool = True
    #: the cloud is cropped to the bounds and voxel-filtered at this size (scene units; 0 = off)
    obstacle_voxel: float = 0.02
    #: each point of the cloud stands for a ball of this radius (scene units); None: the voxel
    #: size, which closes a surface sampled on a grid up to 1.4 voxels apart. The filtered balls get
    #: this radius plus how far the filter moved points (at most the voxel's diagonal), so they
    #: cover every original ball: filtering never opens a gap a path could slip through.
    obstacle_radius: float | None = None


def time_parameterize(path: np.ndarray, max_velocity: np.ndarray | float,
                      max_acceleration: np.ndarray | float | None = None, min_dt: float = 1e-3) -> np.ndarray:
    """Times of the waypoints of path (N, dof), scene units -> (N,) seconds, t[0] = 0, strictly increasing.

    Without max_acceleration each segment runs at the largest constant speed no joint exceeds;
    with it, each segment is a rest-to-rest trapezoid (or triangle) profile for its limiting joint.
    """
    p = np.asarray(path, dtype=np.float64)
    if p.ndim != 2 or len(p) == 0:
        raise ValueError(f"path must be (N, dof) with N >= 1, got {p.shape}")
    v = np.broadcast_to(np.asarray(max_velocity, dtype=np.float64), (p.shape[1],))
    if not (np.all(np.isfinite(v)) and np.all(v > 0)):
        raise ValueError(f"max_velocity must be positive, got {v}")
    d = np.abs(np.diff(p, axis=0))  # (N-1, dof)
    if max_acceleration is None:
        dt = (d / v).max(axis=1, initial=0.0)
    else:
        a = np.broadcast_to(np.asarray(max_acceleration, dtype=np.float64), (p.shape[1],))
        if not (np.all(np.isfinite(a)) and np.all(a > 0)):
            raise ValueError(f"max_acceleration must be positive, got {a}")
        # per joint: triangle 2 sqrt(d/a) if it never reaches v (d < v^2/a), else d/v + v/a
        tri = 2.0 * np.sqrt(d / a)
        trap = d / v + v / a
        dt = np.where(d < v * v / a, tri, trap).max(axis=1, initial=0.0)
    dt = np.maximum(dt, min_dt)
    return np.concatenate([[0.0], np.cumsum(dt)])


def _dedupe(path: np.ndarray, tol: float = 1e-12) -> np.ndarray:
    """Drop waypoints equal to their predecessor (zero-length segments). path: (N, dof)."""
    if len(path) < 2:
        return path
    keep = np.concatenate([[True], np.abs(np.diff(path, axis=0)).max(axis=1) > tol])
    return path[keep]


PlannerSource = Callable[[str], Planner]


class PlanService:
    """PlanPath over a trained run (``ntrl_core.run.Run``) or a planner factory ``name -> Planner``.

    ``source`` may be None (nothing trained yet: every request gets NO_MODEL) and can be swapped
    later with ``set_source`` (e.g. when training finishes). ``robot`` defaults to ``run.robot``.
    Planners are built once per name and cached. ``on_obstacles(points (N, 3))`` is called with
    every non-empty request cloud; ``last_obstacles`` keeps the latest.

    Obstacle clouds (``config.use_obstacles``): a request's cloud, or when it has none the latest
    one given to ``set_obstacles``, is added to the trained scene for that request: start and
    goal are checked against it, the planners avoid it (the learned field still guides them) and
    the path is validated against it. This needs a robot with ``with_obstacles`` (point robots)
    and a Run as the source; a planner factory's planners only have their paths checked.
    """

    def __init__(self, source: Any = None, robot: Any = None, config: PlanServiceConfig | None = None,
                 factory: MsgFactory | None = None, planners: tuple[str, ...] = PLANNERS,
                 on_obstacles: Callable[[np.ndarray], None] | None = None) -> None:
        self.config = config or PlanServiceConfig()
        self.factory = factory or MsgFactory("rosbags")
        self.planners = tuple(planners)
        self.on_obstacles = on_obstacles
        self.last_obstacles: np.ndarray | None = None
        self._lock = threading.Lock()  # planners and their caches are not re-entrant
        self._cache: dict[str, Planner] = {}
        self._make: PlannerSource | None = None
        self._run: Any = None
        self.robot = None
        self._latest: tuple[np.ndarray, float] | None = None  # set_obstacles: points, spread
        self._live: dict[str, Any] = {}  # the last obstacle cloud's robot and planners
        #: seconds the last handle() took, request in -> response out (for PlanEvent.latency)
        self.last_latency = 0.0
        self.set_source(source, robot)

    def set_source(self, source: Any, robot: Any = None) -> None:
        """Swap the run or planner factory (drops cached planners)."""
        with self._lock:
            self._cache.clear()
            self._live = {}
            self._run = None
            if source is None:
                self._make, self.robot = None, robot
            elif hasattr(source, "planner") and hasattr(source, "robot"):  # an ntrl_core Run
                self._make, self.robot = source.planner, robot if robot is not None else source.robot
                self._run = source
            elif callable(source):
                if robot is None:
                    raise ValueError("a planner factory needs the robot it plans for")
                self._make, self.robot = source, robot
            else:
                raise TypeError(f"source must be a Run, a callable name -> Planner or None, not {type(source)}")

    def set_obstacles(self, points: np.ndarray | None, spread: float = 0.0) -> None:
        """The latest obstacle cloud (N, dof), scene units (None or empty: none), used by
        requests that carry no cloud of their own. spread: the points were filtered already and
        every original point lies within this of one of them (``CloudAccumulator.spread``)."""
        pts = None if points is None else np.asarray(points, dtype=np.float64)
        if pts is not None and (pts.ndim != 2 or len(pts) == 0):
            pts = None
        if not (np.isfinite(spread) and spread >= 0):
            raise ValueError(f"spread must be a non-negative number, got {spread}")
        with self._lock:
            self._latest = None if pts is None else (pts, float(spread))

    def warm_up(self, planner: str | None = None, seed: int = 0) -> float:
        """Plan once between two random free configurations, so that the first request does not
        pay for the lazy set-up (the planner, the field's numpy copy, the clearance's candidate
        grid, torch's first calls): tens of milliseconds on the gantry. planner: None = the
        default; at most a second of planning. -> seconds it took; 0.0 when there is nothing to
        warm (no run, no free pair found, or the plan raised: a warm-up never raises, the first
        request reports problems)."""
        name = planner or self.config.default_planner
        with self._lock:
            if self._make is None or self.robot is None or name not in self.planners:
                return 0.0
            t0 = time.perf_counter()
            try:
                robot = self.robot
                rng = np.random.default_rng(seed)
                q = rng.uniform(robot.lower, robot.upper, size=(64, robot.dof))
                q = q[robot.exact_clearance(q) > max(self.config.min_clearance, 1e-3)]
                if len(q) < 2:
                    return 0.0
                self._planner(name).plan(q[0], q[1], min(self.config.default_planning_time, 1.0))
            except Exception:  # noqa: BLE001 - see the docstring
                return 0.0
            return time.perf_counter() - t0

    # --- the service ---------------------------------------------------------------------

    def handle(self, request: Any, response: Any = None) -> Any:
        """PlanPath_Request -> PlanPath_Response (filled in place when ``response`` is given). Never raises."""
        t0 = time.perf_counter()
        out = dict(error_code=ErrorCode.PLANNING_FAILED, message="", planning_time=0.0, planner="",
                   trajectory=None)
        try:
            with self._lock:
                out.update(self._handle(request))
        except _Reject as r:
            out.update(getattr(r, "fields", {}), error_code=r.code, message=r.message)
        except Exception as e:  # noqa: BLE001 - a service must answer, whatever went wrong
            out.update(error_code=ErrorCode.PLANNING_FAILED, message=f"internal error: {type(e).__name__}: {e}")
        try:
            if out["trajectory"] is None:
                out["trajectory"] = self._trajectory(np.zeros((0, self._dof())), np.zeros(0))
            return self._fill(response, out)
        except Exception as e:  # noqa: BLE001 - even building the message failed: answer bare
            bare = dict(error_code=ErrorCode.PLANNING_FAILED, planning_time=float(out["planning_time"]),
                        message=f"internal error building the response: {type(e).__name__}: {e}", planner="")
            return self._fill(response, bare)
        finally:
            self.last_latency = time.perf_counter() - t0

    def _fill(self, response: Any, fields: dict) -> Any:
        if response is None:
            return self.factory.new(RESPONSE_TYPE, **fields)
        for k, v in fields.items():
            setattr(response, k, v)
        return response

    def _dof(self) -> int:
        return int(self.robot.dof) if self.robot is not None else 0

    def _handle(self, req: Any) -> dict:
        cfg = self.config
        if self._make is None or self.robot is None:
            raise _Reject(ErrorCode.NO_MODEL, "no trained run is loaded")
        robot = self.robot
        names = list(robot.joint_names)

        name = str(getattr(req, "planner", "") or "").strip() or cfg.default_planner
        if name not in self.planners:
            raise _Reject(ErrorCode.UNKNOWN_PLANNER,
                          f"unknown planner {name!r}; choose from {', '.join(self.planners)}")
        try:
            limit = float(getattr(req, "allowed_planning_time", 0.0))
        except (TypeError, ValueError):
            raise _Reject(ErrorCode.INVALID_REQUEST, "allowed_planning_time is not a number") from None
        if not math.isfinite(limit) or limit < 0:
            raise _Reject(ErrorCode.INVALID_REQUEST, f"allowed_planning_time must be >= 0 s, got {limit}")
        limit = limit or cfg.default_planning_time

        try:
            start = joint_positions(getattr(req, "start", None), names)
        except ValueError as e:
            raise _Reject(ErrorCode.INVALID_ROBOT_STATE, f"start: {e}") from None
        try:
            goal = joint_positions(getattr(req, "goal", None), names)
        except ValueError as e:
            raise _Reject(ErrorCode.INVALID_GOAL_CONSTRAINTS, f"goal: {e}") from None

        us, ug = np.asarray(robot.to_unit(start), dtype=np.float64), np.asarray(robot.to_unit(goal), dtype=np.float64)
        lo, hi = robot.lower, robot.upper
        for u, q, what, code in ((us, start, "start", ErrorCode.START_STATE_INVALID),
                                 (ug, goal, "goal", ErrorCode.GOAL_STATE_INVALID)):
            if np.any(u < lo) or np.any(u > hi):
                bad = [n for n, x, l_, h_ in zip(names, u, lo, hi) if not l_ <= x <= h_]
                lims = np.stack([robot.from_unit(lo), robot.from_unit(hi)], axis=1)
                raise _Reject(code, f"{what} {np.round(q, 6).tolist()} is outside the joint limits "
                                    f"{np.round(lims, 6).tolist()} on {', '.join(bad)}")
        clear = robot.exact_clearance(np.stack([us, ug]))
        if not float(clear[0]) > cfg.min_clearance:
            raise _Reject(ErrorCode.START_STATE_IN_COLLISION,
                          f"start {np.round(start, 6).tolist()} is in collision (clearance {float(clear[0]):.3g})")
        if not float(clear[1]) > cfg.min_clearance:
            raise _Reject(ErrorCode.GOAL_IN_COLLISION,
                          f"goal {np.round(goal, 6).tolist()} is in collision (clearance {float(clear[1]):.3g})")

        cloud = getattr(req, "obstacles", None)
        pts, spread = self._latest or (None, 0.0)
        if cloud is not None and int(getattr(cloud, "width", 0)) * int(getattr(cloud, "height", 0)) > 0:
            try:
                pts, spread = pointcloud2_to_xyz(cloud), 0.0
            except ValueError as e:
                raise _Reject(ErrorCode.INVALID_OBSTACLES, f"obstacles: {e}") from None
            self.last_obstacles = pts
            if self.on_obstacles is not None:
                self.on_obstacles(pts)
        robot, planner, n_obst = self._with_obstacles(pts, spread, name)
        if n_obst:
            clear = robot.exact_clearance(np.stack([us, ug]))
            for c, q, what, code in ((clear[0], start, "start", ErrorCode.START_STATE_IN_COLLISION),
                                     (clear[1], goal, "goal", ErrorCode.GOAL_IN_COLLISION)):
                if not float(c) > cfg.min_clearance:
                    raise _Reject(code, f"{what} {np.round(q, 6).tolist()} is in collision with the obstacle "
                                        f"cloud ({n_obst} points; clearance {float(c) * robot.scale:.3g})")

        t_plan = time.perf_counter()
        result = planner.plan(us, ug, limit * cfg.planner_time_fraction)
        elapsed = time.perf_counter() - t_plan
        base = dict(planning_time=elapsed, planner=str(result.planner))
        if not result.success:
            err = result.error or "no path found"
            said = any(w in err.lower() for w in ("time limit", "timed out", "timeout"))
            timed_out = said or elapsed >= limit * cfg.planner_time_fraction
            code = ErrorCode.TIMED_OUT if timed_out else ErrorCode.PLANNING_FAILED
            raise _RejectWith(code, f"{name}: {err}", base)
        if elapsed > limit + cfg.time_grace_s:
            raise _RejectWith(ErrorCode.TIMED_OUT,
                              f"{name} found a path after {elapsed:.3g} s > allowed {limit:.3g} s", base)

        path = np.asarray(result.path, dtype=np.float64)
        if path.ndim != 2 or path.shape[1] != robot.dof or len(path) == 0:
            raise _RejectWith(ErrorCode.INVALID_MOTION_PLAN, f"planner returned a path of shape {path.shape}", base)
        if (np.abs(path[0] - us).max() > cfg.endpoint_tol) or (np.abs(path[-1] - ug).max() > cfg.endpoint_tol):
            raise _RejectWith(ErrorCode.INVALID_MOTION_PLAN, "planner's path does not join start and goal", base)
        v = validate_path(robot, path, min_clearance=cfg.min_clearance)
        if not v.valid:
            raise _RejectWith(ErrorCode.INVALID_MOTION_PLAN, f"path failed validation: {v.reason}", base)

        # exact endpoints in scene units: the controller must start where the robot is
        q = np.asarray(robot.from_unit(path), dtype=np.float64)
        q[0], q[-1] = start, goal
        q = _dedupe(q)
        times = time_parameterize(q, cfg.max_velocity, cfg.max_acceleration, cfg.min_segment_time)
        msg = f"ok: {len(q)} waypoints, {times[-1]:.3g} s, min clearance {v.min_clearance * robot.scale:.3g}"
        if n_obst:
            msg += f", around {n_obst} obstacle points"
        return dict(base, error_code=ErrorCode.SUCCESS, message=msg, trajectory=self._trajectory(q, times))

    def _with_obstacles(self, pts: np.ndarray | None, spread: float, name: str) -> tuple[Any, Planner, int]:
        """(robot, planner, number of obstacle points) for a request with cloud ``pts`` (N, 3),
        scene units, or None, whose points stand for original points within ``spread``. The
        robot and planners of the last cloud are kept for the next request with the same cloud
        (a node's latest cloud changes far less often than requests)."""
        cfg = self.config
        base = self.robot
        if pts is None or not cfg.use_obstacles or not hasattr(base, "with_obstacles"):
            return base, self._planner(name), 0
        if pts.ndim != 2 or pts.shape[1] < base.dof:
            raise _Reject(ErrorCode.INVALID_OBSTACLES, f"obstacles: need (N, {base.dof}) points, got {pts.shape}")
        if self._live.get("source") is not pts:
            q = np.zeros((len(pts), 3))
            q[:, : base.dof] = pts[:, : base.dof]  # a planar robot ignores z
            q = q[np.all(np.isfinite(q), axis=1)]
            q = q[crop_to_bounds(q[:, : base.dof], base.from_unit(base.lower), base.from_unit(base.upper),
                                 mask=True)]
            if cfg.obstacle_voxel > 0 and len(q):
                q, moved = voxel_downsample_with_spread(q, cfg.obstacle_voxel)
                spread += moved
            q = q[:, : base.dof]
            radius = cfg.obstacle_radius if cfg.obstacle_radius is not None else (cfg.obstacle_voxel or None)
            if radius is not None or spread > 0:  # None: the cloud's own spacing decides
                radius = (radius or 0.0) + spread
            robot = base.with_obstacles(q, radius) if len(q) else base
            self._live = {"source": pts, "robot": robot, "n": len(q), "planners": {}}
        live = self._live
        if live["n"] == 0:
            return base, self._planner(name), 0
        planner = live["planners"].get(name)
        if planner is None:
            if self._run is not None:
                try:
                    planner = self._run.planner(name, robot=live["robot"])
                except ValueError as e:
                    raise _Reject(ErrorCode.NO_MODEL, str(e)) from None
            else:  # a factory plans in its own scene; the path is still checked against the cloud
                planner = self._planner(name)
            live["planners"][name] = planner
        return live["robot"], planner, live["n"]

    def _planner(self, name: str) -> Planner:
        p = self._cache.get(name)
        if p is None:
            try:
                p = self._make(name)
            except ValueError as e:
                code = ErrorCode.NO_MODEL if "trained field" in str(e) else ErrorCode.UNKNOWN_PLANNER
                raise _Reject(code, str(e)) from None
            self._cache[name] = p
        return p

    def _trajectory(self, q: np.ndarray, times: np.ndarray):
        """trajectory_msgs/JointTrajectory of points q (N, dof), scene units, at times (N,) s."""
        f = self.factory
        names = list(self.robot.joint_names) if self.robot is not None else []
        points = [f.new("trajectory_msgs/msg/JointTrajectoryPoint", positions=f.float64s(qi),
                        time_from_start=duration_msg(float(t), f)) for qi, t in zip(q, times)]
        header = f.new("std_msgs/msg/Header", frame_id=self.config.frame_id)
        return f.new("trajectory_msgs/msg/JointTrajectory", header=header, joint_names=names, points=points)

    # --- logging -------------------------------------------------------------------------

    def event(self, request: Any, response: Any, stamp: float | tuple[int, int], latency: float):
        """An ntrl_msgs/PlanEvent recording one call (for topics and bags, which cannot hold srv types)."""
        from .conversions import time_msg

        f = self.factory
        cloud = getattr(request, "obstacles", None)
        n_obst = int(getattr(cloud, "width", 0)) * int(getattr(cloud, "height", 0)) if cloud is not None else 0
        n_obst = min(max(n_obst, 0), 2**32 - 1)  # uint32 field; a malformed cloud may claim more
        return f.new(EVENT_TYPE, stamp=time_msg(stamp, f), latency=float(latency), start=request.start,
                     goal=request.goal, requested_planner=str(request.planner),
                     allowed_planning_time=float(request.allowed_planning_time), obstacle_points=n_obst,
                     error_code=int(response.error_code), message=str(response.message),
                     planning_time=float(response.planning_time), planner=str(response.planner),
                     trajectory=response.trajectory)


class _RejectWith(_Reject):
    """A refusal after planning ran: keeps planning_time and planner for the response."""

    def __init__(self, code: int, message: str, fields: dict) -> None:
        super().__init__(code, message)
        self.fields = fields


def make_request(start: np.ndarray, goal: np.ndarray, joint_names: list[str], planner: str = "",
                 allowed_planning_time: float = 0.0, obstacles: Any = None, factory: MsgFactory | None = None):
    """A PlanPath_Request from (dof,) start/goal positions in scene units (tests, tools, clients)."""
    from .conversions import joint_state_msg

    f = factory or MsgFactory("rosbags")
    kw = dict(start=joint_state_msg(joint_names, start, factory=f), goal=joint_state_msg(joint_names, goal, factory=f),
              planner=planner, allowed_planning_time=float(allowed_planning_time))
    if obstacles is not None:
        kw["obstacles"] = obstacles
    return f.new("ntrl_msgs/srv/PlanPath_Request", **kw)
