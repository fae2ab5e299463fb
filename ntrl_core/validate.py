"""Dense validation of paths against the robot's exact geometry.

A path counts only if every point of every segment is collision free. With a robot whose
clearance is L-Lipschitz in q (a point robot: L = 1), a clearance c > 0 at q certifies the whole
ball of radius c / L around q, so segments are walked in certified steps ("sphere tracing"):
the check is exact, not sampled, and stops early in tight spots only when the clearance drops
below ``min_clearance``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .robot import Robot, lipschitz_bound


@dataclass
class Validation:
    valid: bool
    #: index of the first segment found in collision (or -1)
    segment: int = -1
    #: smallest clearance seen along the path (unit lengths)
    min_clearance: float = float("inf")
    reason: str = ""


def validate_path(
    robot: Robot,
    path: np.ndarray,
    min_clearance: float = 1e-6,
    max_checks: int = 2_000_000,
) -> Validation:
    """Certify a piecewise-linear path in unit coordinates. path: (N, dof), N >= 1."""
    path = np.asarray(path, dtype=np.float64)
    if path.ndim != 2 or path.shape[1] != robot.dof or len(path) == 0:
        return Validation(False, reason=f"path must be (N, {robot.dof})")
    if not np.all(np.isfinite(path)):
        return Validation(False, reason="path has non-finite points")
    lo, hi = robot.lower - 1e-9, robot.upper + 1e-9
    if np.any(path < lo) or np.any(path > hi):
        return Validation(False, reason="path leaves the joint bounds")
    L = lipschitz_bound(robot)
    lowest = float("inf")
    # Walk all segments in lockstep: one batched clearance query per round.
    a, b = path[:-1], path[1:]
    if len(a) == 0:
        c = float(robot.exact_clearance(path)[0])
        ok = c > min_clearance
        return Validation(ok, -1 if ok else 0, c, "" if ok else "point in collision")
    seg_len = np.linalg.norm(b - a, axis=1)
    u = (b - a) / np.maximum(seg_len, 1e-300)[:, None]
    # trace each segment from both ends: half the rounds of a one-way walk
    tf = np.zeros(len(a))  # certified from a
    tb = np.zeros(len(a))  # certified from b
    active = np.ones(len(a), dtype=bool)
    checks = 0
    while active.any():
        idx = np.nonzero(active)[0]
        q = np.concatenate([a[idx] + tf[idx, None] * u[idx], b[idx] - tb[idx, None] * u[idx]])
        c = robot.exact_clearance(q)
        checks += len(q)
        lowest = min(lowest, float(c.min()))
        cf, cb = c[: len(idx)], c[len(idx):]
        bad = (cf <= min_clearance) | (cb <= min_clearance)
        if bad.any():
            seg = int(idx[np.argmax(bad)])
            return Validation(False, seg, lowest, f"collision on segment {seg}")
        tf[idx] += cf / L
        tb[idx] += cb / L
        # both end points are checked in the first round; a segment is done once the two
        # certified stretches overlap
        active[idx[tf[idx] + tb[idx] >= seg_len[idx]]] = False
        if checks > max_checks:
            return Validation(False, -1, lowest, "validation budget exceeded (path hugs obstacles)")
    return Validation(True, -1, lowest, "")


def path_length(path: np.ndarray) -> float:
    """Sum of segment lengths. path: (N, dof)."""
    path = np.asarray(path, dtype=np.float64)
    if len(path) < 2:
        return 0.0
    return float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum())
