"""The fast-marching planner: solve T from the goal on a grid, then descend -grad T from the start.

A classical baseline (and ground-truth planner for small problems): the path is the grid
approximation of the time-optimal path under S*, so its quality is bounded by the grid, and the
cost is the FMM solve (~n^dim log n). Every reported success passed ``validate_path``.

Descent: steps of ``step_cells`` (default half a cell) along -grad T (central differences of T on
the grid, obstacle cells filled with a large T, interpolated multilinearly). Where that step does
not decrease the interpolated T (on ridges of T, where two optimal paths split around an
obstacle, or next to obstacles where T is NaN) the best of a fan of directions is taken instead.
The descent ends within a cell diagonal of the goal and joins it with a straight segment. The
path keeps about a cell away from obstacles (interpolated T is NaN closer than that).
"""
from __future__ import annotations

import time
from collections import OrderedDict

import numpy as np

from ..baselines.fmm import FMMField, fmm_travel_time, interpolate_grid
from ..robot import Robot
from ..speed import SpeedField
from ..validate import path_length, validate_path
from .base import PlanResult
from .problem import check_point


class FMMPlanner:
    """Gradient descent on a fast-marching travel-time field.

    n: cells per axis (default 256 in 2D, 96 in 3D). The solved field of the last ``cache_size``
    goals is kept (evaluation often reuses goals); ``planning_time_s`` includes the FMM solve
    when the field was not cached (``info["fmm_cached"]`` says which, ``info["fmm_time_s"]``
    gives the solve time).
    """

    name = "fmm"

    def __init__(
        self,
        robot: Robot,
        speed: SpeedField,
        n: int | None = None,
        order: int = 2,
        step_cells: float = 0.5,
        cache_size: int = 4,
        min_clearance: float = 1e-6,
    ) -> None:
        self.robot = robot
        self.speed = speed
        self.dof = int(robot.dof)
        if self.dof not in (2, 3):
            raise ValueError(f"FMMPlanner works on 2D/3D grids, got dof {self.dof}")
        self.n = int(n) if n is not None else (256 if self.dof == 2 else 96)
        self.order = order
        self.step_cells = step_cells
        self.cache_size = cache_size
        self.min_clearance = min_clearance
        self._cache: OrderedDict[tuple, tuple[FMMField, np.ndarray]] = OrderedDict()

    # --- field cache -------------------------------------------------------------------------
    def field(self, goal: np.ndarray) -> tuple[FMMField, np.ndarray, bool]:
        """(field, grad T on the grid (n,)*dim + (dim,), cached?) for goal: (dim,)."""
        key = tuple(np.round(np.asarray(goal, dtype=np.float64), 12).tolist())
        if key in self._cache:
            self._cache.move_to_end(key)
            f, g = self._cache[key]
            return f, g, True
        f = fmm_travel_time(self.robot, self.speed, goal, self.n, order=self.order)
        # Obstacle / unreachable cells get a large finite T so the gradient points away from them.
        finite = np.isfinite(f.T)
        big = (f.T[finite].max() if finite.any() else 1.0) * 2.0 + 1.0
        Tf = np.where(finite, f.T, big)
        grad = np.stack(np.gradient(Tf, *f.spacing), axis=-1)
        self._cache[key] = (f, grad)
        while len(self._cache) > self.cache_size:
            self._cache.popitem(last=False)
        return f, grad, False

    # --- planning ----------------------------------------------------------------------------
    def plan(self, start: np.ndarray, goal: np.ndarray, time_limit: float | None = None) -> PlanResult:
        """start, goal: (dof,) unit coordinates -> PlanResult(planner="fmm").

        time_limit is checked after the fact (FMM is not anytime): a plan that took longer is
        reported as a failure.
        """
        t0 = time.perf_counter()
        empty = np.zeros((0, self.dof))
        err_s, start = check_point(self.robot, start, "start", self.min_clearance)
        err_g, goal = check_point(self.robot, goal, "goal", self.min_clearance)
        if err_s or err_g:
            return PlanResult(False, empty, time.perf_counter() - t0, self.name, error=err_s or err_g)
        try:
            f, grad, cached = self.field(goal)
        except ValueError as e:
            return PlanResult(False, empty, time.perf_counter() - t0, self.name, error=f"fmm: {e}")
        path, err = self._descend(f, grad, start, goal)
        info = {"fmm_cached": cached, "fmm_time_s": 0.0 if cached else f.solve_time_s, "n": self.n}
        if err is None:
            v = validate_path(self.robot, path, min_clearance=self.min_clearance)
            if not v.valid:
                err = f"fmm path failed validation: {v.reason}"
            info["min_clearance"] = v.min_clearance
        elapsed = time.perf_counter() - t0
        if err is None and time_limit is not None and elapsed > time_limit:
            err = f"time limit exceeded ({elapsed:.3g} s > {time_limit:.3g} s)"
        if err is not None:
            return PlanResult(False, path, elapsed, self.name, error=err, info=info)
        return PlanResult(True, path, elapsed, self.name, length=path_length(path), info=info)

    def plan_batch(self, starts: np.ndarray, goals: np.ndarray, time_limit: float | None = None) -> list[PlanResult]:
        """starts, goals: (P, dof) -> P results (goals repeated in the batch share one solve)."""
        starts = np.asarray(starts, dtype=np.float64)
        goals = np.asarray(goals, dtype=np.float64)
        return [self.plan(s, g, time_limit) for s, g in zip(starts, goals)]

    def _descend(
        self, f: FMMField, grad: np.ndarray, start: np.ndarray, goal: np.ndarray
    ) -> tuple[np.ndarray, str | None]:
        """Normalised gradient descent from start: returns ((N, dof) path ending at goal, error)."""
        h = self.step_cells * float(f.spacing.min())
        reach = max(float(np.linalg.norm(f.spacing)), 2.0 * h)  # "within a cell of the goal"
        T0 = float(f.time_at(start[None])[0])
        if T0 == np.inf:
            return start[None], "fmm: start is unreachable from the goal"
        if np.isnan(T0):
            # start within a cell of an obstacle: accept any first step onto finite T
            # (the gradient of the filled field points away from the obstacle)
            finite = f.T[np.isfinite(f.T)]
            T0 = float(finite.max()) if finite.size else 1.0
            T_cur = np.inf
        else:
            T_cur = T0
        lo, hi = self.robot.lower, self.robot.upper
        dirs = _directions(self.dof)
        # Speed <= 1, so the optimal path is at most T0 long; allow generous slack.
        max_steps = int(4.0 * T0 / h) + 10 * self.n
        x = start.copy()
        pts = [x.copy()]
        for _ in range(max_steps):
            if np.linalg.norm(x - goal) <= reach:
                pts.append(goal.copy())
                return np.asarray(pts), None
            g = interpolate_grid(grad, f.axes, x[None])[0]
            gn = float(np.linalg.norm(g))
            cand = np.clip(x - h * g / gn, lo, hi) if np.isfinite(gn) and gn > 1e-12 else x
            T_c = float(f.time_at(cand[None])[0])
            if not (np.isfinite(T_c) and T_c < T_cur):
                # The gradient fails on ridges of T (two optimal paths around an obstacle: the
                # central differences cancel) and next to obstacles (NaN cells); fall back to
                # the best of a fan of directions, which picks one side of the ridge.
                ring = np.clip(x + h * dirs, lo, hi)
                T_ring = f.time_at(ring)
                T_ring = np.where(np.isfinite(T_ring), T_ring, np.inf)
                k = int(np.argmin(T_ring))
                if not T_ring[k] < T_cur:
                    return np.asarray(pts), "fmm: descent stuck (no direction decreases T)"
                cand, T_c = ring[k], float(T_ring[k])
            x, T_cur = cand, T_c
            pts.append(x.copy())
        return np.asarray(pts), "fmm: descent did not reach the goal within the step budget"


def _directions(dim: int) -> np.ndarray:
    """A fan of unit directions: 32 in 2D, 64 (Fibonacci sphere) in 3D. -> (K, dim)."""
    if dim == 2:
        a = np.linspace(0.0, 2 * np.pi, 32, endpoint=False)
        return np.stack([np.cos(a), np.sin(a)], axis=1)
    k = np.arange(64) + 0.5
    z = 1 - 2 * k / 64
    phi = np.pi * (3 - np.sqrt(5)) * k
    r = np.sqrt(1 - z**2)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)
