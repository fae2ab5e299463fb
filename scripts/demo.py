"""Demo: plan in a maze and a cluttered 3D scene, write the contour figure, print a table.

Uses the trained runs in pretrained/ (or retrains them with --retrain) and compares the
learned planners with RRTConnect and fast marching on the same problems and the same
validity check.
"""
from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from ntrl_core.evaluate import summarise  # noqa: E402
from ntrl_core.run import Run  # noqa: E402

SCENES = {"maze_a": "config/scenes/maze_a.yaml", "c3d_0": "config/scenes/c3d_0.yaml"}
PLANNERS = ("mppi", "gradient", "fallback", "rrtconnect", "fmm")


def problems(run: Run, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """n start/goal pairs in free space, at least a tenth of the scene apart."""
    rng = np.random.default_rng(seed)
    free = run.scene.sample_free(20 * n, rng, margin=0.01)
    s, g = free[: 10 * n], free[10 * n:]
    keep = np.linalg.norm(s - g, axis=1) > 0.1
    return s[keep][:n], g[keep][:n]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--retrain", action="store_true", help="train the fields instead of using pretrained/")
    ap.add_argument("--problems", type=int, default=10)
    ap.add_argument("--time-limit", type=float, default=2.0, help="seconds per plan")
    ap.add_argument("--out", default="out/demo")
    args = ap.parse_args()
    out = ROOT / args.out
    out.mkdir(parents=True, exist_ok=True)
    runs = {}
    for name, scene in SCENES.items():
        run_dir = ROOT / "pretrained" / name
        if args.retrain:
            run_dir = out / "runs" / name
            print(f"[demo] training {name} -> {run_dir}", flush=True)
            subprocess.run([sys.executable, "-m", "ntrl_core.cli", "train", str(ROOT / scene), "--out", str(run_dir)],
                           check=True)
        runs[name] = Run.load(run_dir)

    maze = runs["maze_a"]
    fig = out / "maze_a_contours.png"
    from ntrl_core.plots import plot_field

    # four starts to the goal the figure shows; only validated successes are drawn
    s, g = problems(maze, 4, seed=1)
    planner = maze.planner("fallback")
    res = [planner.plan(a, g[0], args.time_limit) for a in s]
    plot_field(maze, g[0], fig, paths=[r.path for r in res if r.success])
    print(f"[demo] contour figure: {fig} (paths to the starred goal, solved by "
          f"{', '.join(r.planner for r in res if r.success) or 'none'})")

    rows = []
    for name, run in runs.items():
        starts, goals = problems(run, args.problems, seed=0)
        per = {}
        for pl in PLANNERS:
            planner = run.planner(pl)
            limit = None if pl == "fmm" else args.time_limit  # fast marching is not anytime
            per[pl] = [planner.plan(a, b, limit) for a, b in zip(starts, goals)]
        # lengths over the problems every planner solved: a planner that fails the long
        # problems would otherwise show the shortest mean
        common = [i for i in range(len(starts)) if all(res[i].success for res in per.values())]
        for pl, res in per.items():
            sm = summarise(res)
            ln = np.mean([res[i].length for i in common]) * run.scene.scale if common else float("nan")
            rows.append((name, pl, sm["success_rate"], sm["median_time_s"], ln, len(common),
                         ",".join(f"{k}:{v}" for k, v in sm["solved_by"].items())))
    hdr = f"{'scene':8s} {'planner':11s} {'success':>8s} {'median ms':>10s} {'mean length*':>13s}  solved by"
    print(hdr)
    print("-" * len(hdr))
    for name, pl, sr, med, ln, nc, by in rows:
        print(f"{name:8s} {pl:11s} {sr:8.1%} {1e3 * med:10.2f} {ln:9.3f} ({nc:d})  {by}")
    print("(* mean over the (n) problems that every planner solved, scene units; every success "
          "validated against the exact geometry)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
