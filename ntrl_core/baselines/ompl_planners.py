"""Sampling-based baselines through the OMPL 2.x Python bindings (the ``ompl`` PyPI wheels).

Facts about these bindings (ompl 2.0.1, nanobind): ``from ompl import base as ob, geometric as
og, util as ou``; ``og.RRTConnect``, ``og.PRM``, ``og.PRMstar``, ``og.RRTstar``, ... exist, but
**LazyPRM is not bound** (asking for "lazyprm" raises ValueError). Python callables work as state
validity checkers, and ``ob.MotionValidator`` can be subclassed in Python. ``ou.RNG.setSeed``
seeds OMPL's global RNG (it must be called before the first RNG is created, so the seed only
takes effect once per process: tests seed early; repeated runs in one process differ).

Motion checking. By default (``resolution=0.001``) a Python motion validator samples each
motion every 0.001 x (longest extent of the space) and tests all samples in one vectorised call
(``robot.is_free``: a pixel lookup for images), which is what makes RRTConnect usable in a maze:
the cost of a Python callback is the call, not the points. With ``resolution=None`` each motion is
*certified* exactly, walking it in steps of the clearance (the same sphere tracing as
``validate_path``), at one Python call per step. Either way the final path is judged by
``validate_path``; a path that fails is re-simplified once at a 10x finer resolution and, if it
still fails, reported as a failure.

PRM keeps its roadmap between queries on the same planner object (``clearQuery`` between
queries, which is how PRM is meant to be used): the first query pays for roadmap construction,
later ones only grow it as needed within their time limit. ``info["roadmap_vertices"]`` reports
its size.
"""
from __future__ import annotations

import time

import numpy as np

from ..planners.base import PlanResult
from ..planners.problem import check_point
from ..robot import Robot, lipschitz_bound
from ..validate import path_length, validate_path

try:  # the wheels are optional for the rest of ntrl_core
    from ompl import base as ob
    from ompl import geometric as og
    from ompl import util as ou
except ImportError:  # pragma: no cover - exercised only without the wheels
    ob = og = ou = None

ALGORITHMS = ("rrtconnect", "prm", "prmstar", "rrtstar")
_seeded = False


def seed_ompl(seed: int) -> bool:
    """Seed OMPL's global RNG; only the first call in a process has an effect. Returns if it did."""
    global _seeded
    if ou is None or _seeded:
        return False
    ou.RNG.setSeed(max(int(seed), 1))  # OMPL rejects 0
    _seeded = True
    return True


def _segment_free(robot: Robot, a: np.ndarray, b: np.ndarray, min_clearance: float, max_steps: int = 100_000) -> bool:
    """Exact check of the straight segment a -> b (dof,) by sphere tracing on the clearance."""
    L = lipschitz_bound(robot)
    d = b - a
    n = float(np.linalg.norm(d))
    t = 0.0
    for _ in range(max_steps):
        q = a + (t / n) * d if n > 0 else a
        c = float(robot.exact_clearance(q[None])[0])
        if c <= min_clearance:
            return False
        if t >= n:
            return True
        t = min(t + c / L, n)
    return False


def _segment_free_sampled(robot: Robot, a: np.ndarray, b: np.ndarray, step: float, min_clearance: float) -> bool:
    """Sampled check of a -> b: every point ``step`` apart is free, tested in ONE vectorised call
    (the cost of a Python validity callback is its call, not its points)."""
    n = max(int(np.ceil(float(np.linalg.norm(b - a)) / step)), 1)
    q = a + np.linspace(0.0, 1.0, n + 1)[:, None] * (b - a)
    is_free = getattr(robot, "is_free", None)
    if is_free is not None and min_clearance <= 1e-6:
        return bool(is_free(q).all())
    return bool((robot.exact_clearance(q) > min_clearance).all())


if ob is not None:

    class _SampledMotionValidator(ob.MotionValidator):
        """Batched sampled motion check; validate_path certifies the final path exactly."""

        def __init__(self, si, robot: Robot, step: float, min_clearance: float) -> None:
            super().__init__(si)
            self._robot, self._step, self._min, self._dof = robot, step, min_clearance, robot.dof

        def checkMotion(self, s1, s2) -> bool:
            a = np.array([s1[i] for i in range(self._dof)])
            b = np.array([s2[i] for i in range(self._dof)])
            return _segment_free_sampled(self._robot, a, b, self._step, self._min)

    class _ExactMotionValidator(ob.MotionValidator):
        """Certified straight-line motion check (see module docstring)."""

        def __init__(self, si, robot: Robot, min_clearance: float) -> None:
            super().__init__(si)
            self._robot = robot
            self._min = min_clearance
            self._dof = robot.dof

        def checkMotion(self, s1, s2) -> bool:
            a = np.array([s1[i] for i in range(self._dof)])
            b = np.array([s2[i] for i in range(self._dof)])
            return _segment_free(self._robot, a, b, self._min)


class OMPLPlanner:
    """RRTConnect / PRM (and PRM*, RRT*) in the robot's unit configuration space.

    State validity: robot.exact_clearance(q) > min_clearance (a Python callback). Timing
    (``planning_time_s``) covers setup of the query, solve and simplification.

    algorithm: "rrtconnect" | "prm" | "prmstar" | "rrtstar" ("lazyprm" is not bound: ValueError).
    simplify: run ``SimpleSetup.simplifySolution`` (at most 1 s, within the time limit).
    resolution: the motion check samples each segment at this fraction of the space's longest
    extent and tests all samples in one vectorised call (default 0.001; in a 10 x 10 maze 100 % of
    problems in 0.5 s median, against 70 % in 2.3 s for the exact walk, whose per-step Python
    calls dominate); None: exact certified motion checks. Either way validate_path certifies
    the returned path. seed: OMPL's global seed (first use per process).
    range_: the tree planners' maximum extension length (OMPL's default when None).
    """

    def __init__(
        self,
        robot: Robot,
        algorithm: str = "rrtconnect",
        simplify: bool = True,
        resolution: float | None = 0.001,
        min_clearance: float = 1e-6,
        seed: int | None = 1,
        range_: float | None = None,
    ) -> None:
        if ob is None:
            raise ImportError("the ompl wheels are not installed (pip install ompl)")
        algo = algorithm.lower()
        if algo == "lazyprm":
            raise ValueError("LazyPRM is not available in the OMPL 2.x Python bindings (ompl wheels)")
        if algo not in ALGORITHMS:
            raise ValueError(f"unknown OMPL algorithm {algorithm!r}; choose one of {ALGORITHMS}")
        if seed is not None:
            seed_ompl(seed)
        ou.setLogLevel(ou.LOG_ERROR)
        self.robot = robot
        self.algorithm = algo
        self.name = algo
        self.simplify = simplify
        self.resolution = resolution
        self.min_clearance = min_clearance
        self.dof = int(robot.dof)
        self._range = range_
        self._exact: OMPLPlanner | None = None  # built on first need (see plan)
        self._build()

    def _build(self) -> None:
        dof = self.dof
        self.space = ob.RealVectorStateSpace(dof)
        bounds = ob.RealVectorBounds(dof)
        for i in range(dof):
            bounds.setLow(i, float(self.robot.lower[i]))
            bounds.setHigh(i, float(self.robot.upper[i]))
        self.space.setBounds(bounds)
        self.si = ob.SpaceInformation(self.space)
        robot, margin = self.robot, self.min_clearance

        is_free = getattr(robot, "is_free", None)

        def valid(s) -> bool:
            q = np.array([[s[i] for i in range(dof)]])
            # the exact occupancy test where the robot has one (a pixel lookup for images):
            # validate_path still certifies every returned path against the margin
            if is_free is not None and margin <= 1e-6:
                return bool(is_free(q)[0])
            return bool(robot.exact_clearance(q)[0] > margin)

        self._valid = valid  # keep the callback alive as long as the planner
        self.si.setStateValidityChecker(valid)
        if self.resolution is None:
            self._mv = _ExactMotionValidator(self.si, robot, margin)
            self.si.setMotionValidator(self._mv)
        else:
            # resolution: fraction of the longest extent of the unit bounds, as OMPL counts it
            extent = float(np.max(np.asarray(self.robot.upper) - np.asarray(self.robot.lower)))
            self._mv = _SampledMotionValidator(self.si, robot, float(self.resolution) * extent, margin)
            self.si.setMotionValidator(self._mv)
        self.si.setup()
        self.ss = og.SimpleSetup(self.si)
        if self.algorithm == "rrtconnect":
            self.planner = og.RRTConnect(self.si)
        elif self.algorithm == "rrtstar":
            self.planner = og.RRTstar(self.si)
        elif self.algorithm == "prmstar":
            self.planner = og.PRMstar(self.si)
        else:
            self.planner = og.PRM(self.si)
        if self._range is not None and hasattr(self.planner, "setRange"):
            self.planner.setRange(float(self._range))
        self.ss.setPlanner(self.planner)
        self._roadmap = self.algorithm in ("prm", "prmstar")

    # --- helpers ------------------------------------------------------------------------------
    def _state(self, q: np.ndarray):
        s = self.space.allocState()
        for i in range(self.dof):
            s[i] = float(q[i])
        return s

    def _to_array(self, path) -> np.ndarray:
        states = [[s[i] for i in range(self.dof)] for s in path.getStates()]
        return np.array(states, dtype=np.float64).reshape(-1, self.dof)

    # --- planning -----------------------------------------------------------------------------
    def plan(self, start: np.ndarray, goal: np.ndarray, time_limit: float | None = 30.0) -> PlanResult:
        """start, goal: (dof,) unit coordinates -> PlanResult(planner=self.algorithm).

        Invalid inputs give success=False with an error, never an exception.
        """
        t0 = time.perf_counter()
        time_limit = 30.0 if time_limit is None else float(time_limit)
        empty = np.zeros((0, self.dof))
        err_s, start = check_point(self.robot, start, "start", self.min_clearance)
        err_g, goal = check_point(self.robot, goal, "goal", self.min_clearance)
        if err_s or err_g:
            return PlanResult(False, empty, time.perf_counter() - t0, self.name, error=err_s or err_g)

        if self._roadmap:
            self.planner.clearQuery()  # keep the roadmap, forget the last start/goal
        else:
            self.ss.clear()
        self.ss.getProblemDefinition().clearSolutionPaths()
        self.ss.setStartAndGoalStates(self._state(start), self._state(goal))
        status = self.ss.solve(max(time_limit - (time.perf_counter() - t0), 1e-3))
        info: dict = {"status": str(status)}
        if self._roadmap:
            info["roadmap_vertices"] = int(self.planner.milestoneCount())
        if not self.ss.haveExactSolutionPath():
            return PlanResult(False, empty, time.perf_counter() - t0, self.name,
                              error=f"ompl {self.algorithm}: no exact solution ({status})", info=info)
        raw = self._to_array(self.ss.getSolutionPath())
        info["raw_length"] = path_length(raw)
        info["raw_states"] = len(raw)
        path = raw
        if self.simplify:
            remaining = max(time_limit - (time.perf_counter() - t0), 0.0)
            self.ss.simplifySolution(min(remaining, 1.0))
            path = self._to_array(self.ss.getSolutionPath())
        v = validate_path(self.robot, path, min_clearance=self.min_clearance)
        if not v.valid and self.resolution is not None:
            path, v = self._resimplify(raw)
            info["resimplified"] = True
        if not v.valid and self.resolution is not None:
            # the raw path itself clips a corner between motion samples: plan again with the
            # exact (sphere-tracing) motion validator in the time that is left
            remaining = time_limit - (time.perf_counter() - t0)
            if remaining > 0:
                if self._exact is None:
                    self._exact = OMPLPlanner(self.robot, self.algorithm, simplify=self.simplify, resolution=None,
                                              min_clearance=self.min_clearance, seed=None, range_=self._range)
                r = self._exact.plan(start, goal, remaining)
                info["replanned_exact"] = True
                if r.success:
                    info.update({k: v_ for k, v_ in r.info.items() if k not in info})
                    return PlanResult(True, r.path, time.perf_counter() - t0, self.name, length=r.length,
                                      info=info)
        elapsed = time.perf_counter() - t0
        info["min_clearance"] = v.min_clearance
        if not v.valid:
            return PlanResult(False, path, elapsed, self.name,
                              error=f"ompl {self.algorithm} path failed validation: {v.reason}", info=info)
        # OMPL's endpoints are our start/goal up to float noise; pin them exactly.
        path[0], path[-1] = start, goal
        return PlanResult(True, path, elapsed, self.name, length=path_length(path), info=info)

    def _resimplify(self, raw: np.ndarray):
        """Re-check the raw path with a 10x finer discrete motion checker and simplify again."""
        fine = OMPLPlanner(self.robot, "rrtconnect", simplify=False, resolution=self.resolution / 10.0,
                           min_clearance=self.min_clearance, seed=None)
        p = og.PathGeometric(fine.si)
        for q in raw:
            p.append(fine._state(q))
        if self.simplify:
            og.PathSimplifier(fine.si).simplifyMax(p)
        path = fine._to_array(p)
        return path, validate_path(self.robot, path, min_clearance=self.min_clearance)

    def plan_batch(self, starts: np.ndarray, goals: np.ndarray, time_limit: float | None = 30.0) -> list[PlanResult]:
        """starts, goals: (P, dof) -> P results; time_limit applies to each query."""
        return [self.plan(s, g, time_limit) for s, g in zip(np.asarray(starts), np.asarray(goals))]
