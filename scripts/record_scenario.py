#!/usr/bin/env python3
"""Record a simulated scenario bag: depth-camera clouds of a scene, then plan requests.

A pinhole depth camera ray-casts an ntrl scene (sphere tracing on the obstacles' exact
distance), adds depth noise and pixel dropouts (NaN points, so the cloud is organised and not
dense, like a real driver's) and publishes sensor_msgs/PointCloud2 at --rate Hz into a RunBag
(/ntrl/cloud); then --requests PlanEvents with only the request part filled (random collision-
free start/goal pairs, joints x, y, z) at 1 Hz on /ntrl/plan_events. The scene is mapped
linearly onto the gantry workspace (--workspace-lower/--workspace-upper, default 0..2 m).
Replay the bag with ``ntrl replay OUT --out DIR``.

    python scripts/record_scenario.py --scene config/scenes/c3d_0.yaml --out /tmp/scn --clouds 10 --requests 10
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from ntrl_core.scene.io import load_scene  # noqa: E402
from ntrl_ros.bag import CLOUD, EVENTS, RunBag  # noqa: E402
from ntrl_ros.conversions import joint_state_msg, time_msg, xyz_to_pointcloud2  # noqa: E402
from ntrl_ros.interfaces import MsgFactory  # noqa: E402

NAMES = ["x", "y", "z"]


class Mapping:
    """Scene units <-> workspace (gantry) metres: w = (s - scene.lower) * k + ws_lower, one k for all axes."""

    def __init__(self, scene, ws_lower: np.ndarray, ws_upper: np.ndarray) -> None:
        self.scene, self.lo = scene, np.asarray(ws_lower, dtype=np.float64)
        self.k = float(np.min((np.asarray(ws_upper) - self.lo) / (scene.upper - scene.lower)))
        self.hi = self.lo + (scene.upper - scene.lower) * self.k

    def to_scene(self, w: np.ndarray) -> np.ndarray:
        return (w - self.lo) / self.k + self.scene.lower

    def to_ws(self, s: np.ndarray) -> np.ndarray:
        return (s - self.scene.lower) * self.k + self.lo

    def distance(self, w: np.ndarray) -> np.ndarray:
        """Distance (workspace metres) from points (N, 3) to the nearest obstacle (walls excluded)."""
        s = self.to_scene(w)
        d = np.full(len(w), np.inf)
        for ob in self.scene.obstacles:
            d = np.minimum(d, ob.exact_distance(s))
        return d * self.k


def camera_rays(position: np.ndarray, target: np.ndarray, width: int, height: int, fov_deg: float) -> np.ndarray:
    """Unit ray directions (height * width, 3) of a pinhole camera at position looking at target."""
    fwd = target - position
    fwd /= np.linalg.norm(fwd)
    up = np.array([0.0, 0.0, 1.0]) if abs(fwd[2]) < 0.99 else np.array([0.0, 1.0, 0.0])
    right = np.cross(fwd, up)
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    f = 0.5 * width / np.tan(0.5 * np.radians(fov_deg))
    u, v = np.meshgrid(np.arange(width) + 0.5 - 0.5 * width, np.arange(height) + 0.5 - 0.5 * height)
    d = fwd[None] * f + u.reshape(-1, 1) * right[None] + v.reshape(-1, 1) * down[None]
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def ray_cast(m: Mapping, origin: np.ndarray, dirs: np.ndarray, max_range: float, eps: float = 1e-3,
             iters: int = 96) -> np.ndarray:
    """Sphere tracing: hit points (R, 3), NaN for rays that leave the workspace or exceed max_range."""
    t = np.zeros(len(dirs))
    hit = np.zeros(len(dirs), dtype=bool)
    alive = np.ones(len(dirs), dtype=bool)
    for _ in range(iters):
        idx = np.flatnonzero(alive)
        if len(idx) == 0:
            break
        p = origin + t[idx, None] * dirs[idx]
        inside = np.all((p >= m.lo - 1e-9) & (p <= m.hi + 1e-9), axis=1) | (t[idx] == 0)
        d = m.distance(p)
        h = inside & (d < eps)
        hit[idx[h]] = True
        gone = ~inside | (t[idx] > max_range)
        alive[idx[h | gone]] = False
        step = np.maximum(d, eps)
        t[idx] += np.where(h | gone, 0.0, step)
    out = origin + t[:, None] * dirs
    out[~hit] = np.nan
    return out


def record(scene_path: str, out: str, clouds: int = 10, requests: int = 10, seed: int = 0, rate: float = 5.0,
           width: int = 80, height: int = 60, fov: float = 70.0, noise: float = 0.004, dropout: float = 0.02,
           views: int = 1, ws_lower=(0.0, 0.0, 0.0), ws_upper=(2.0, 2.0, 2.0), frame_id: str = "world",
           planner: str = "", planning_time: float = 5.0) -> dict:
    """Write the scenario bag at ``out``; returns a small summary dict."""
    rng = np.random.default_rng(seed)
    scene = load_scene(scene_path)
    if scene.dim != 3:
        raise SystemExit(f"record_scenario: {scene_path} is {scene.dim}D; a depth camera needs a 3D scene")
    m = Mapping(scene, np.asarray(ws_lower, float), np.asarray(ws_upper, float))
    f = MsgFactory()
    centre = 0.5 * (m.lo + m.hi)
    size = m.hi - m.lo
    t0 = 1_700_000_000.0  # bag time: a fixed epoch, so bags of equal arguments are equal
    hits = 0
    with RunBag(out, split_s=0) as bag:
        bag.write_parameters({"scene": str(scene_path), "seed": seed, "clouds": clouds, "requests": requests,
                              "rate": rate, "width": width, "height": height, "fov": fov, "noise": noise,
                              "dropout": dropout, "views": views, "workspace": [m.lo.tolist(), m.hi.tolist()]},
                             int(t0 * 1e9))
        for i in range(clouds):
            # camera above a top corner of the workspace (orbiting with views > 1), looking at the centre
            a = 2 * np.pi * ((i % views) / views) + np.pi / 4
            pos = centre + np.array([0.75 * size[0] * np.cos(a), 0.75 * size[1] * np.sin(a), 0.45 * size[2]])
            pos = np.clip(pos, m.lo + 1e-3, m.hi - 1e-3)
            dirs = camera_rays(pos, centre, width, height, fov)
            pts = ray_cast(m, pos, dirs, max_range=2.0 * float(np.linalg.norm(size)))
            ok = np.isfinite(pts).all(axis=1)
            depth = np.linalg.norm(pts - pos, axis=1)
            sigma = noise * (1.0 + depth**2)  # depth noise grows with range, as in stereo/ToF cameras
            pts[ok] += dirs[ok] * rng.normal(0.0, sigma[ok])[:, None]
            pts[rng.uniform(size=len(pts)) < dropout] = np.nan
            hits += int(np.isfinite(pts).all(axis=1).sum())
            t = t0 + 1.0 + i / rate
            bag.write_cloud(xyz_to_pointcloud2(pts, frame_id, t, f, height=height), int(t * 1e9))
        # free start/goal pairs with a little margin, in workspace metres
        free = m.to_ws(scene.from_unit(scene.sample_free(2 * requests, rng, margin=0.02)))
        for j in range(requests):
            t = t0 + 2.0 + clouds / rate + j
            start, goal = (joint_state_msg(NAMES, q, t, f) for q in free[2 * j: 2 * j + 2])
            ev = f.new("ntrl_msgs/msg/PlanEvent", stamp=time_msg(t, f), start=start, goal=goal,
                       requested_planner=planner, allowed_planning_time=float(planning_time))
            bag.write(EVENTS, ev, int(t * 1e9))
    size_b = sum(p.stat().st_size for p in Path(out).iterdir())
    return {"bag": str(out), "clouds": clouds, "points_per_cloud": hits / max(clouds, 1), "requests": requests,
            "bytes": size_b, "workspace": [m.lo.tolist(), m.hi.tolist()], "topics": [CLOUD, EVENTS]}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--scene", default=str(ROOT / "config" / "scenes" / "c3d_0.yaml"), help="3D scene YAML")
    p.add_argument("--out", required=True, help="bag directory to create")
    p.add_argument("--clouds", type=int, default=10, help="number of clouds")
    p.add_argument("--requests", type=int, default=10, help="number of plan requests")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--rate", type=float, default=5.0, help="clouds per second (bag time)")
    p.add_argument("--width", type=int, default=80, help="camera pixels")
    p.add_argument("--height", type=int, default=60)
    p.add_argument("--fov", type=float, default=70.0, help="horizontal field of view, degrees")
    p.add_argument("--noise", type=float, default=0.004, help="depth noise sigma at 0 m (grows with range^2), m")
    p.add_argument("--dropout", type=float, default=0.02, help="fraction of pixels with no return")
    p.add_argument("--views", type=int, default=1, help="camera poses to orbit through (1 = fixed camera)")
    p.add_argument("--workspace-lower", type=float, nargs=3, default=[0.0, 0.0, 0.0])
    p.add_argument("--workspace-upper", type=float, nargs=3, default=[2.0, 2.0, 2.0])
    p.add_argument("--planner", default="", help="planner named in the requests ('' = the node's default)")
    p.add_argument("--planning-time", type=float, default=5.0)
    a = p.parse_args(argv)
    if a.clouds < 0 or a.requests < 0 or a.width < 1 or a.height < 1 or a.views < 1 or a.rate <= 0:
        p.error("counts must be >= 0, camera size and views >= 1, rate > 0")
    if Path(a.out).exists():
        p.error(f"{a.out} exists already")
    s = record(a.scene, a.out, a.clouds, a.requests, a.seed, a.rate, a.width, a.height, a.fov, a.noise, a.dropout,
               a.views, a.workspace_lower, a.workspace_upper, planner=a.planner, planning_time=a.planning_time)
    print(json.dumps(s))
    return 0


if __name__ == "__main__":
    sys.exit(main())
