"""Diagnostic: where do trained fields err against fast marching, near the goal or far from it,
beside walls or in the open?

For each run and each evaluation goal (default_eval_goals, as training's evaluation), T on the
--grid cell centres is compared with fast marching solved on --ref-grid cells (read at the same
centres), over the reachable free cells, as `ntrl fmm-error` does. The error is then split by
the reference time's quartiles (q0: the quarter of cells nearest the goal in time, q3: the
farthest) and by clearance (below or above the speed's d_max). Every figure is a mean absolute
(or signed: ``bias``) error divided by the mean reference time over all the goal's cells, so the
parts of one row weigh as they enter ``rel``.

    python scripts/diag_error_by_range.py ours=RUN_A ntf=RUN_B --goals 10 --json out.json
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from ntrl_core.baselines.fmm import fmm_travel_time, grid_centres, grid_points  # noqa: E402
from ntrl_core.evaluate import _resample, default_eval_goals, field_on_grid  # noqa: E402
from ntrl_core.run import Run  # noqa: E402


def split_errors(t: np.ndarray, ref: np.ndarray, clearance: np.ndarray, d_max: float) -> dict[str, float]:
    """t, ref, clearance: (N,) over one goal's compared cells -> the split errors (fractions)."""
    e, scale = t - ref, ref.mean()
    out = {"rel": np.abs(e).mean() / scale, "bias": e.mean() / scale}
    near = clearance < d_max
    out["near_wall"] = np.abs(e[near]).sum() / len(e) / scale  # shares of rel: near + open = rel
    out["open"] = np.abs(e[~near]).sum() / len(e) / scale
    edges = np.quantile(ref, [0.0, 0.25, 0.5, 0.75, 1.0])
    bins = np.clip(np.searchsorted(edges, ref, side="right") - 1, 0, 3)
    for j in range(4):
        sel = bins == j
        out[f"q{j}"] = np.abs(e[sel]).mean() / scale  # the quartile's own mean (not a share)
        out[f"bias_q{j}"] = e[sel].mean() / scale
    return {k: float(v) for k, v in out.items()}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+", help="NAME=RUN_DIR, fields of the same scene")
    ap.add_argument("--grid", type=int, default=128)
    ap.add_argument("--ref-grid", type=int, default=1024)
    ap.add_argument("--goals", type=int, default=10)
    ap.add_argument("--json")
    a = ap.parse_args()
    torch.set_num_threads(1)
    runs = {}
    for spec in a.runs:
        name, sep, path = spec.partition("=")
        if not sep:
            ap.error(f"{spec!r} is not NAME=RUN_DIR")
        runs[name] = Run.load(path)
    first = next(iter(runs.values()))
    robot, speed = first.robot, first.speed
    d_max = float(speed.cfg.d_max)  # unit coordinates, as the clearance
    n = a.grid
    clearance = robot.exact_clearance(grid_points(grid_centres(robot, n))).reshape((n,) * robot.dof)
    rows: dict[str, list[dict]] = {k: [] for k in runs}
    for i, goal in enumerate(default_eval_goals(robot, a.goals)):
        coarse = fmm_travel_time(robot, speed, goal, n).T
        fine = _resample(fmm_travel_time(robot, speed, goal, a.ref_grid).T, robot, a.ref_grid, n)
        ok = np.isfinite(coarse) & np.isfinite(fine)
        for k, run in runs.items():
            t = field_on_grid(run.model, robot, goal, n)
            rows[k].append(split_errors(t[ok], fine[ok], clearance[ok], d_max))
        print(f"goal {i}: " + "  ".join(f"{k} {rows[k][-1]['rel']:.2%}" for k in runs), flush=True)
    means = {k: {key: float(np.mean([r[key] for r in v])) for key in v[0]} for k, v in rows.items()}
    keys = list(next(iter(means.values())))
    print("| run | " + " | ".join(keys) + " |")
    for k, m in means.items():
        print(f"| {k} | " + " | ".join(f"{m[key]:.2%}" for key in keys) + " |")
    if a.json:
        Path(a.json).write_text(json.dumps({"command": " ".join(sys.argv), "d_max": d_max, "mean": means,
                                            "per_goal": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
