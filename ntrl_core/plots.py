"""Figures: T contours over the speed field beside fast marching (the paper's maze figure),
paths over the scene, and training curves."""
from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from .baselines.fmm import fmm_travel_time, grid_centres, grid_points  # noqa: E402
from .evaluate import field_on_grid  # noqa: E402


def _slice(arr: np.ndarray, axes, goal: np.ndarray) -> tuple[np.ndarray, tuple]:
    """3D fields are shown as the z slice through the goal."""
    if arr.ndim == 2:
        return arr, axes[:2]
    k = int(np.argmin(np.abs(axes[2] - goal[2])))
    return arr[:, :, k], axes[:2]


def plot_field(run, goal: np.ndarray, out: str | Path, grid: int = 200, levels: int = 30,
               paths: Sequence[np.ndarray] = (), error_panel: bool = True) -> None:
    """Learned T(., goal) and fast marching, contours over S*, and (error_panel) their
    difference, where a wall the field leaks through shows as a region too low; scene units."""
    robot, scene = run.robot, run.scene
    n = grid if scene.dim == 2 else min(grid, 96)
    axes = grid_centres(robot, n)
    pts = grid_points(axes)
    free = (robot.exact_clearance(pts) > 0).reshape([len(a) for a in axes])
    speed = run.speed(torch.as_tensor(pts)).numpy().reshape(free.shape)
    t_model = np.where(free, field_on_grid(run.model, robot, goal, n, run.context()), np.nan) * scene.scale
    t_fmm = fmm_travel_time(robot, run.speed, goal, n).T * scene.scale
    t_fmm = np.where(np.isfinite(t_fmm), t_fmm, np.nan)
    vmax = np.nanpercentile(t_fmm, 99)
    lv = np.linspace(0, vmax, levels)
    fig, axs = plt.subplots(1, 3 if error_panel else 2, figsize=(16.5 if error_panel else 11, 5.2),
                            constrained_layout=True)
    s2, (ax0, ax1) = _slice(speed, axes, goal)
    # unit -> scene units, axis by axis
    x0, x1 = ax0 * scene.scale + scene.center[0], ax1 * scene.scale + scene.center[1]
    g = scene.from_unit(goal)
    for ax, t, title in ((axs[0], t_model, "NTRL (learned)"), (axs[1], t_fmm, "fast marching")):
        t2, _ = _slice(t, axes, goal)
        im = ax.pcolormesh(x0, x1, s2.T, cmap="viridis", vmin=0, vmax=1, shading="auto")
        ax.contour(x0, x1, t2.T, levels=lv, colors="k", linewidths=0.6)
        ax.plot(g[0], g[1], "r*", ms=12)
        for p in paths:
            ps = scene.from_unit(np.asarray(p))
            ax.plot(ps[:, 0], ps[:, 1], "-", color="orange", lw=1.5)
        ax.set_aspect("equal")
        ax.set_title(title)
        ax.set_xlabel("x")
        ax.set_ylabel("y")
    fig.colorbar(im, ax=axs[:2], shrink=0.8, label="speed S*")
    ok = np.isfinite(t_model) & np.isfinite(t_fmm)
    if error_panel:
        ax = axs[2]
        d2, _ = _slice(t_model - t_fmm, axes, goal)
        lim = float(np.nanpercentile(np.abs(d2), 99)) if np.isfinite(d2).any() else 1.0
        em = ax.pcolormesh(x0, x1, d2.T, cmap="RdBu_r", vmin=-lim, vmax=lim, shading="auto")
        ax.plot(g[0], g[1], "k*", ms=12)
        ax.set_aspect("equal")
        ax.set_title("learned - fast marching (blue: too low)")
        fig.colorbar(em, ax=ax, shrink=0.8, label="T error (scene units)")
    # a 3D field is drawn as one slice, but the error is over the whole grid: the title says both
    where = f", slice z = {g[2]:.3g}" if scene.dim == 3 else ""
    title = f"{scene.name}: T contours{where}"
    if ok.any():
        mae = float(np.abs(t_model[ok] - t_fmm[ok]).mean())
        title += (f"; mean |T - T_fmm| over the {n}^{scene.dim} grid = {mae:.3g} "
                  f"({mae / np.nanmean(t_fmm[ok]):.2%})")
    fig.suptitle(title)
    fig.savefig(out, dpi=110)
    plt.close(fig)


def plot_training(records: Sequence[dict], out: str | Path) -> None:
    """Loss and (where logged) the relative error against fast marching, per epoch."""
    fig, ax = plt.subplots(figsize=(6, 3.5), constrained_layout=True)
    ep = [r["epoch"] for r in records]
    ax.semilogy(ep, [r["loss"] for r in records], label="loss")
    ev = [(r["epoch"], r["rel_error"]) for r in records if "rel_error" in r]
    if ev:
        ax2 = ax.twinx()
        ax2.plot(*zip(*ev), "o-", color="C1", label="rel. error vs FMM")
        ax2.set_ylabel("relative error")
    ax.set_xlabel("epoch")
    ax.set_ylabel("loss")
    fig.savefig(out, dpi=110)
    plt.close(fig)
