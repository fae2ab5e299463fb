"""Fast-marching ground truth: the travel time T(x; goal) of the speed field S* on a grid.

Everything is in unit coordinates (scene/base.py): a grid of N cells per axis over the robot's
unit bounds, values stored at cell centres x_i = lo + (i + 0.5) (hi - lo) / N, arrays indexed
``[i_x, i_y(, i_z)]`` (``indexing="ij"``, axis 0 = x). Bounds need not be square, so the spacing
differs per axis. T is in unit time = unit length / unit speed (S* is dimensionless, <= 1).

Conventions of an :class:`FMMField`:

* ``T`` is NaN in cells whose exact clearance is <= 0 (obstacles), +inf in free cells that the
  front never reached (regions cut off from the goal), finite elsewhere.
* ``S`` is the speed on the same grid, NaN in obstacle cells.

The goal is seeded as a small ball of radius r: skfmm marches from the ball's surface, and
r / S(goal) is added back so that T is the time from the goal point itself; cells inside the
ball get |x - goal| / S(goal). r is at least half a cell diagonal (so that some cell centre lies
inside) and grows to a few cells where S* is provably constant over the ball, which makes the
seed exact and cuts the point-source error of fast marching several-fold (free space, 256^2,
order 2: max |T - |x - g|| ~ 0.1 cell).
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import skfmm
import torch

from ..robot import lipschitz_bound
from ..speed import SpeedField


def _unit_bounds(robot_or_scene) -> tuple[np.ndarray, np.ndarray]:
    """(lower, upper) unit bounds of a Robot (lower/upper) or a Scene (unit_lower/unit_upper)."""
    if hasattr(robot_or_scene, "unit_lower"):
        return np.asarray(robot_or_scene.unit_lower, float), np.asarray(robot_or_scene.unit_upper, float)
    return np.asarray(robot_or_scene.lower, float), np.asarray(robot_or_scene.upper, float)


def grid_centres(robot_or_scene, n: int) -> tuple[np.ndarray, ...]:
    """Per-axis cell-centre coordinates, a tuple of dim arrays of shape (n,), unit coordinates.

    x_i = lo + (i + 0.5) (hi - lo) / n, axis order = coordinate order (use with indexing="ij").
    """
    if n < 2:
        raise ValueError(f"need at least 2 cells per axis, got {n}")
    lo, hi = _unit_bounds(robot_or_scene)
    return tuple(lo[k] + (np.arange(n) + 0.5) * (hi[k] - lo[k]) / n for k in range(len(lo)))


def grid_points(axes: tuple[np.ndarray, ...]) -> np.ndarray:
    """All grid points, (prod n_k, dim), in C order of the "ij" grid (reshape back to the grid)."""
    mesh = np.meshgrid(*axes, indexing="ij")
    return np.stack([m.reshape(-1) for m in mesh], axis=-1)


def interpolate_grid(values: np.ndarray, axes: tuple[np.ndarray, ...], points: np.ndarray) -> np.ndarray:
    """Multilinear (bi-/trilinear) interpolation of a grid of values at arbitrary points.

    values: grid of shape (n_0, ..., n_{dim-1}) (possibly with trailing channel axes, e.g.
    (n_0, n_1, dim) for a gradient); axes: per-axis centres; points: (M, dim) -> (M,) or
    (M, channels...). Points outside the hull of the cell centres are clamped onto it.
    NaN/inf in any contributing corner propagate (a NaN result means "next to an obstacle").
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, len(axes))
    dim = len(axes)
    idx0 = []
    fracs = []
    for k, ax in enumerate(axes):
        h = (ax[-1] - ax[0]) / (len(ax) - 1)
        s = np.clip((points[:, k] - ax[0]) / h, 0.0, len(ax) - 1)
        i = np.minimum(np.floor(s).astype(np.int64), len(ax) - 2)
        idx0.append(i)
        fracs.append(s - i)
    out = None
    # Sum over the 2^dim corners; weights are products of per-axis (1 - f) or f.
    for corner in range(2**dim):
        w = np.ones(len(points))
        index = []
        for k in range(dim):
            bit = (corner >> k) & 1
            w = w * (fracs[k] if bit else 1.0 - fracs[k])
            index.append(idx0[k] + bit)
        v = values[tuple(index)]
        wb = w.reshape(w.shape + (1,) * (v.ndim - 1))
        # skip zero weights so that an inf/NaN corner the point does not touch cannot leak in
        with np.errstate(invalid="ignore"):
            term = np.where(wb > 0, wb * v, 0.0)
        out = term if out is None else out + term
    return out


@dataclass
class FMMField:
    """A solved travel-time field. T, S: grid (n,)*dim; axes: per-axis centres; goal: (dim,)."""

    T: np.ndarray
    S: np.ndarray
    axes: tuple[np.ndarray, ...]
    goal: np.ndarray
    solve_time_s: float = float("nan")

    @property
    def spacing(self) -> np.ndarray:
        """(dim,) cell size per axis, unit lengths."""
        return np.array([(a[-1] - a[0]) / (len(a) - 1) for a in self.axes])

    def time_at(self, points: np.ndarray) -> np.ndarray:
        """Interpolated T at points: (M, dim) -> (M,); NaN next to obstacles, inf if unreachable."""
        return interpolate_grid(self.T, self.axes, points)


def fmm_travel_time(
    robot_or_scene,
    speed: SpeedField,
    goal_u: np.ndarray,
    n: int,
    order: int = 2,
    seed_cells: float = 4.0,
    through_obstacles: bool = False,
) -> FMMField:
    """Solve |grad T| = 1 / S* from goal_u on an n^dim grid of the unit bounds.

    through_obstacles=False: obstacles are impassable (the planner's truth). True: obstacle
    cells keep the slow speed S*(d <= d_min) that training sees there, i.e. the same PDE the
    network is trained on; T is still reported NaN inside obstacles.

    robot_or_scene supplies the grid bounds; clearance and speed come from ``speed.robot``
    (exact clearance, so robot radius and safety margins are included). goal_u: (dim,) unit
    coordinates. Returns an :class:`FMMField`; raises ValueError if the goal is not free.
    """
    t0 = time.perf_counter()
    robot = speed.robot
    axes = grid_centres(robot_or_scene, n)
    dim = len(axes)
    goal = np.asarray(goal_u, dtype=np.float64).reshape(-1)
    if goal.shape != (dim,):
        raise ValueError(f"goal must have {dim} coordinates, got shape {np.shape(goal_u)}")
    g_clear = float(robot.exact_clearance(goal[None])[0])
    if not g_clear > 0:
        raise ValueError(f"goal {goal.tolist()} is not collision free (clearance {g_clear:.3g})")

    pts = grid_points(axes)
    shape = (n,) * dim
    clear = robot.exact_clearance(pts).reshape(shape)
    blocked = ~(clear > 0)
    S = speed.from_distance(torch.from_numpy(clear)).numpy().astype(np.float64)
    S_goal = float(speed.from_distance(torch.tensor([g_clear], dtype=torch.float64))[0])

    dx = np.array([(a[-1] - a[0]) / (n - 1) for a in axes])
    # Seed ball radius: at least half a cell diagonal (some centre lies inside), and up to
    # ``seed_cells`` cells where S* is provably constant in the ball (clearance >= d_max + margin
    # all over it, clearance being 1-Lipschitz), which removes most of the point-source error.
    r_min = 0.5 * float(np.linalg.norm(dx)) * 1.001
    c = speed.cfg
    r_const = (g_clear - c.d_max - c.safety_margin) / lipschitz_bound(robot)
    r = max(r_min, min(seed_cells * float(dx.max()), r_const))
    dist_goal = np.linalg.norm(pts - goal, axis=1).reshape(shape)
    phi = np.ma.MaskedArray(dist_goal - r, mask=blocked & (not through_obstacles))
    inside = (dist_goal < r) & ~blocked
    if not inside.any():
        raise ValueError("goal is too close to an obstacle for this grid: its cells are all blocked")
    speed_grid = S if through_obstacles else np.where(blocked, 1.0, S)
    T = skfmm.travel_time(phi, speed_grid, dx=dx, order=order)
    reached = ~np.ma.getmaskarray(T)
    T = np.where(reached, np.ma.getdata(T), np.inf).astype(np.float64) + r / S_goal
    T[inside] = dist_goal[inside] / S_goal
    T[blocked] = np.nan
    S = np.where(blocked, np.nan, S)
    return FMMField(T=T, S=S, axes=axes, goal=goal, solve_time_s=time.perf_counter() - t0)
