"""Diagnostic: how close are a roadmap's travel times to fast marching, on a scene?

Builds the roadmap that training would build for SCENE (ntrl_core/roadmap.py: the scene kind's
speed, the given graph settings), solves fast marching with impassable obstacles from a few of
its source nodes on a fine grid, and compares T_G(source, node) with fast marching at every node
the roadmap reaches. The roadmap is an upper bound, so the ratio T_G / T_fmm should be a little
above 1 (fast marching's own error aside: use a fine grid).

    python scripts/diag_roadmap.py config/scenes/maze_a.yaml --nodes 20000 --neighbours 64 --grid 1024
"""
from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from ntrl_core.baselines.fmm import fmm_travel_time  # noqa: E402
from ntrl_core.config import defaults_for_kind  # noqa: E402
from ntrl_core.roadmap import RoadmapConfig, build_roadmap  # noqa: E402
from ntrl_core.robot import PointRobot  # noqa: E402
from ntrl_core.scene import load_scene  # noqa: E402
from ntrl_core.speed import SpeedField  # noqa: E402


def compare(rm, robot, speed, grid: int, checked: int, min_time: float = 0.05) -> list[dict]:
    """Per checked source: ratio statistics of T_G against fast marching at the reached nodes."""
    nodes, out = rm.nodes.numpy().astype(np.float64), []
    for k in range(min(checked, len(rm.sources))):
        src = nodes[int(rm.sources[k])]
        ref = fmm_travel_time(robot, speed, src, grid).time_at(nodes)
        tg = rm.times[k].numpy().astype(np.float64)
        ok = np.isfinite(ref) & np.isfinite(tg) & (ref > min_time)
        r = tg[ok] / ref[ok]
        out.append({"source": src.tolist(), "nodes": int(ok.sum()), "unreached": int(np.isinf(tg).sum()),
                    "ratio_median": float(np.median(r)), "ratio_p5": float(np.percentile(r, 5)),
                    "ratio_p95": float(np.percentile(r, 95)),
                    "rel_error": float(np.abs(tg[ok] - ref[ok]).mean() / ref[ok].mean())})
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("scene")
    ap.add_argument("--nodes", type=int, default=20000)
    ap.add_argument("--neighbours", type=int, default=64)
    ap.add_argument("--sources", type=int, default=512)
    ap.add_argument("--grid", type=int, default=1024, help="fast-marching cells per axis")
    ap.add_argument("--checked", type=int, default=3, help="sources compared with fast marching")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json")
    a = ap.parse_args()
    scene = load_scene(a.scene)
    robot = PointRobot(scene)
    speed = SpeedField(robot, defaults_for_kind(scene.kind, robot.dof).speed, scene.kind)
    cfg = RoadmapConfig(nodes=a.nodes, neighbours=a.neighbours, sources=a.sources, seed=a.seed)
    t0 = time.perf_counter()
    rm = build_roadmap(robot, speed, cfg)
    build_s = time.perf_counter() - t0
    rows = compare(rm, robot, speed, a.grid, a.checked)
    for r in rows:
        print(f"source {np.round(r['source'], 3).tolist()}: T_G / T_fmm median {r['ratio_median']:.4f} "
              f"(5-95 %: {r['ratio_p5']:.4f}-{r['ratio_p95']:.4f}), rel. error {r['rel_error']:.2%}, "
              f"{r['nodes']} nodes compared, {r['unreached']} unreached")
    print(f"built in {build_s:.1f} s")
    if a.json:
        Path(a.json).write_text(json.dumps({
            "scene": a.scene, "roadmap": asdict(cfg), "grid": a.grid, "build_s": build_s, "sources": rows,
            "machine": platform.platform(), "date": time.strftime("%Y-%m-%d %H:%M")}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
