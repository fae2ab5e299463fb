"""A planning problem's checks and its result: every planner's input checks (bounds, clearance,
shapes), the result of a refused problem, and the finish of a found path (shortcut, then
the exact check every success passes).
"""
from __future__ import annotations

import time

import numpy as np

from ..robot import Robot
from ..validate import path_length, validate_path
from .base import PlanResult
from .shortcut import ShortcutConfig, shortcut_path


def plan_one(planner, start, goal, time_limit: float | None) -> PlanResult:
    """One problem through ``planner.plan_batch``. start, goal: (dof,) (or (1, dof))."""
    s, g = np.asarray(start), np.asarray(goal)
    return planner.plan_batch(s[None] if s.ndim == 1 else s, g[None] if g.ndim == 1 else g, time_limit)[0]


def check_point(robot: Robot, q, what: str, min_clearance: float = 0.0) -> tuple[str | None, np.ndarray]:
    """Check one configuration (every planner's input check). -> (error or None, q (dof,) float64)."""
    try:
        a = np.asarray(q, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        return f"{what} is not numeric", np.zeros(robot.dof)
    if a.shape != (robot.dof,):
        return f"{what} must have {robot.dof} coordinates, got {a.size}", a
    if not np.all(np.isfinite(a)):
        return f"{what} has non-finite coordinates", a
    if np.any(a < robot.lower - 1e-9) or np.any(a > robot.upper + 1e-9):
        return f"{what} is out of bounds", a
    if not float(robot.exact_clearance(a[None])[0]) > min_clearance:
        return f"{what} is in collision", a
    return None, a


def check_problem(robot: Robot, start: np.ndarray, goal: np.ndarray) -> tuple[str | None, np.ndarray, np.ndarray]:
    """Check one start/goal pair. Returns (error or None, start (dof,), goal (dof,)) as float64."""
    err_s, s = check_point(robot, start, "start")
    if err_s and "not numeric" in err_s:
        return err_s, s, np.zeros(robot.dof)
    err_g, g = check_point(robot, goal, "goal")
    return err_s or err_g, s, g


def check_batch(robot: Robot, starts, goals) -> tuple[list[str | None], np.ndarray, np.ndarray]:
    """starts, goals: (P, dof) (or anything array-like). Returns (errors [P], starts, goals) float64.

    A malformed batch (different counts, not 2-D) gives one error per problem instead of raising.
    """
    try:
        S = np.asarray(starts, dtype=np.float64)
        G = np.asarray(goals, dtype=np.float64)
    except (TypeError, ValueError):
        return ["starts/goals are not numeric"], np.zeros((1, robot.dof)), np.zeros((1, robot.dof))
    if S.ndim == 1:
        S = S[None]
    if G.ndim == 1:
        G = G[None]
    P = max(len(S), len(G))
    if S.ndim != 2 or G.ndim != 2 or len(S) != len(G):
        z = np.zeros((P, robot.dof))
        return [f"starts and goals must both be (P, {robot.dof})"] * P, z, z.copy()
    errors: list[str | None] = []
    S2 = np.zeros((P, robot.dof))
    G2 = np.zeros((P, robot.dof))
    for p in range(P):
        err, s, g = check_problem(robot, S[p], G[p])
        errors.append(err)
        if err is None:
            S2[p], G2[p] = s, g
    return errors, S2, G2


def error_result(planner: str, error: str, start, t0: float) -> PlanResult:
    try:
        path = np.asarray(start, dtype=np.float64).reshape(1, -1)
    except (TypeError, ValueError):
        path = np.zeros((0, 0))
    return PlanResult(False, path, time.perf_counter() - t0, planner, error=error, info={"input_error": True})


def finish_path(
    robot: Robot,
    path: np.ndarray,
    planner: str,
    planning_time_s: float,
    shortcut: ShortcutConfig | None,
    info: dict | None = None,
    rng: np.random.Generator | None = None,
) -> PlanResult:
    """Shortcut (optional) then certify a path. path: (N, dof) from start to goal."""
    info = dict(info or {})
    t0 = time.perf_counter()
    raw_len = path_length(path)
    info["raw_length"] = raw_len
    info["raw_vertices"] = len(path)
    if shortcut is not None:
        path = shortcut_path(robot, path, shortcut, rng=rng)
    v = validate_path(robot, path)
    info["min_clearance"] = v.min_clearance
    dt = planning_time_s + time.perf_counter() - t0
    if not v.valid:
        return PlanResult(False, path, dt, planner, error=f"path failed validation: {v.reason}",
                          length=path_length(path), info=info)
    return PlanResult(True, path, dt, planner, length=path_length(path), info=info)
