"""Evaluation: the time field's error against fast marching, and planners on problem sets."""
from __future__ import annotations

import statistics
from collections.abc import Sequence

import numpy as np
import torch

from .baselines.fmm import fmm_travel_time, grid_centres, grid_points, interpolate_grid
from .model.timefield import TimeField
from .planners.base import Planner, PlanResult
from .robot import Robot
from .scene.base import SceneError
from .speed import SpeedField


@torch.inference_mode()
def field_on_grid(model: TimeField, robot: Robot, goal: np.ndarray, n: int, ctx=None,
                  chunk: int = 65536) -> np.ndarray:
    """T(x_i, goal) at the n^dim cell centres (unit coords, array axes in coordinate order)."""
    axes = grid_centres(robot, n)
    pts = grid_points(axes)
    g = torch.as_tensor(goal, dtype=torch.float32)
    out = []
    for i in range(0, len(pts), chunk):
        q = torch.as_tensor(pts[i:i + chunk], dtype=torch.float32)
        out.append(model(q, g.expand_as(q), ctx).numpy())
    return np.concatenate(out).reshape([len(a) for a in axes])


def fmm_error(model: TimeField, robot: Robot, speed: SpeedField, goals: np.ndarray, n: int,
              ctx=None, ref_grid: int | None = None, refs: dict | None = None) -> dict:
    """Mean absolute and relative error of T against fast marching over the reachable free cells,
    averaged over ``goals`` (G, dof); unit time. rel = mean|T - T_fmm| / mean(T_fmm).
    ``rel_error_per_goal``: the G relative errors that rel_error averages (a list), so that a
    subset of goals (the first three of default_eval_goals) can be compared with other runs.

    ``abs_error``/``rel_error`` use impassable obstacles (the geodesics a planner needs);
    ``*_same_pde`` let fast marching cross obstacles at the slow speed training sees there,
    which isolates the solver's error from the tunnelling the speed model itself allows.
    ref_grid: solve fast marching on this finer grid and compare at the n-grid's cells (the same
    cells); fast marching's own error at n cells is part of the error otherwise (maze_a at 128:
    T 3 % above the converged solution, docs/RESULTS.md 3h).
    refs: a dict that keeps the fast-marching solutions between calls (they depend on the goals
    and grids only), so that training's repeated evaluations solve each once.
    """
    refs = {} if refs is None else refs

    def reference(goal: np.ndarray, through: bool) -> tuple[np.ndarray, np.ndarray | None]:
        key = (goal.tobytes(), through, n, ref_grid)
        if key not in refs:
            coarse = fmm_travel_time(robot, speed, goal, n, through_obstacles=through).T
            fine = (None if not ref_grid else
                    _resample(fmm_travel_time(robot, speed, goal, ref_grid, through_obstacles=through).T,
                              robot, ref_grid, n))
            refs[key] = (coarse, fine)
        return refs[key]

    errs: dict[str, list[float]] = {k: [] for k in ("abs_error", "rel_error", "abs_error_same_pde",
                                                     "rel_error_same_pde", "spurious_minima")}
    for goal in np.atleast_2d(goals):
        t = field_on_grid(model, robot, goal, n, ctx)
        for suffix, through in (("", False), ("_same_pde", True)):
            ref, fine = reference(np.asarray(goal, dtype=np.float64), through)
            ok = np.isfinite(ref)
            if not through:  # among the cells a path reaches
                errs["spurious_minima"].append(spurious_minima(t, ok, robot, goal))
            if fine is not None:
                ref = fine
                ok &= np.isfinite(ref)
            err = np.abs(t[ok] - ref[ok])
            errs["abs_error" + suffix].append(float(err.mean()))
            errs["rel_error" + suffix].append(float(err.mean() / max(ref[ok].mean(), 1e-12)))
    out: dict = {k: float(np.mean(v)) for k, v in errs.items()}
    out["rel_error_per_goal"] = [round(v, 6) for v in errs["rel_error"]]
    return out


def spurious_minima(t: np.ndarray, free: np.ndarray, robot: Robot, goal: np.ndarray, goal_cells: float = 3.0
                    ) -> int:
    """Local minima of a travel-time grid ``t`` (n^dim, cell centres as field_on_grid's) away from
    its goal: the connected regions of ``free`` cells no higher than any free neighbour (3^dim
    neighbourhood), not counting those within ``goal_cells`` cells of the goal. The true field
    has none; a learned one's are where descent stalls, and a lower loss can hide more of them
    as sharper valleys (docs/RESULTS.md 3l)."""
    from scipy import ndimage

    n = t.shape[0]
    tt = np.where(free & np.isfinite(t), t, np.inf)
    low = np.isfinite(tt) & (tt <= ndimage.minimum_filter(tt, size=3, mode="constant", cval=np.inf))
    pts = grid_points(grid_centres(robot, n)).reshape(*t.shape, -1)
    cell = float(np.max((np.asarray(robot.upper) - np.asarray(robot.lower)) / n))
    low &= np.linalg.norm(pts - np.asarray(goal), axis=-1) > goal_cells * cell
    return int(ndimage.label(low, structure=np.ones((3,) * t.ndim))[1])


def _resample(fine: np.ndarray, robot: Robot, m: int, n: int) -> np.ndarray:
    """A travel-time grid of m cells per axis at the centres of an n-cell grid: multilinear over
    the fine cells that are reached (free and finite), so that a centre beside a wall takes its
    free neighbours only; NaN where none is."""
    have = np.isfinite(fine)
    pts = grid_points(grid_centres(robot, n))
    axes = grid_centres(robot, m)
    w = interpolate_grid(have.astype(np.float64), axes, pts)
    v = interpolate_grid(np.where(have, fine, 0.0), axes, pts)
    with np.errstate(invalid="ignore", divide="ignore"):
        out = np.where(w > 1e-9, v / w, np.nan)
    return out.reshape((n,) * len(axes))


def default_eval_goals(robot: Robot, count: int = 3, seed: int = 7) -> np.ndarray:
    """A few fixed free goals, well clear of obstacles, for repeatable error numbers."""
    rng = np.random.default_rng(seed)
    for margin in (0.03, 0.01, 0.0):
        q = rng.uniform(robot.lower, robot.upper, size=(4000, robot.dof))
        q = q[robot.exact_clearance(q) > margin]
        if len(q) >= count:
            return q[:count]
    raise SceneError(f"the scene has no free space (found {len(q)} free points of 4000 drawn in its bounds, "
                     f"{count} needed): do its obstacles cover the bounds?")


def summarise(results: Sequence[PlanResult]) -> dict:
    """Success rate, median and mean time, mean length of the successes, who solved what and, for
    the field planners, from which end (forward, backward, or the two heads met)."""
    n = len(results)
    ok = [r for r in results if r.success]
    times = [r.planning_time_s for r in results]
    by: dict[str, int] = {}
    ends: dict[str, int] = {}
    for r in ok:
        by[r.planner] = by.get(r.planner, 0) + 1
        if "direction" in r.info:
            ends[r.info["direction"]] = ends.get(r.info["direction"], 0) + 1
    out = {
        "problems": n,
        "success_rate": len(ok) / n if n else 0.0,
        "median_time_s": statistics.median(times) if times else float("nan"),
        "mean_time_s": statistics.fmean(times) if times else float("nan"),
        "mean_length": statistics.fmean([r.length for r in ok]) if ok else float("nan"),
        "solved_by": by,
    }
    if ends:
        out["solved_from"] = ends
    return out


def run_problems(planner: Planner, starts: np.ndarray, goals: np.ndarray, time_limit: float | None = None,
                 batch: bool = False) -> list[PlanResult]:
    """Plan each problem (one at a time: latency as a service sees it) or all at once (batch)."""
    if batch:
        return planner.plan_batch(starts, goals, time_limit)
    return [planner.plan(s, g, time_limit) for s, g in zip(starts, goals)]
