#!/usr/bin/env python3
"""Regenerate the example scenes under config/scenes/ from fixed seeds (reproducible).

    python scripts/make_scenes.py [--out config/scenes]
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import trimesh

from ntrl_core.scene import (
    PointCloud,
    Scene,
    TriangleMesh,
    braided_maze,
    cluttered_3d,
    indoor_floorplan,
    perfect_maze,
    write_scene,
)


def example_mesh() -> Scene:
    """A sphere, a box and a cylinder (one watertight .obj) in a 4 x 4 x 2 room."""
    parts = [
        trimesh.creation.icosphere(subdivisions=2, radius=0.5).apply_translation([-0.8, 0.6, 0.8]),
        trimesh.creation.box(extents=[0.8, 1.2, 1.0]).apply_translation([0.9, -0.5, 0.5]),
        trimesh.creation.cylinder(radius=0.3, height=1.6, sections=24).apply_translation([0.6, 1.1, 0.8]),
    ]
    m = trimesh.util.concatenate(parts)
    return Scene(3, [-2, -2, 0], [2, 2, 2], [TriangleMesh(m.vertices, m.faces)], name="example_mesh")


def example_cloud(seed: int = 0) -> Scene:
    """A 3D point cloud: points on a ring-shaped wall and a pillar, in a 4 x 4 x 2 room."""
    rng = np.random.default_rng(seed)
    t = rng.uniform(0.25 * np.pi, 1.75 * np.pi, 1500)  # a ring wall open on one side
    z = rng.uniform(0, 1.5, 1500)
    ring = np.c_[1.2 * np.cos(t), 1.2 * np.sin(t), z]
    a = rng.uniform(0, 2 * np.pi, 500)
    pillar = np.c_[0.2 * np.cos(a) - 0.2, 0.2 * np.sin(a) + 0.3, rng.uniform(0, 2, 500)]
    pts = np.round(np.concatenate([ring, pillar]), 4).astype(np.float32).astype(np.float64)
    return Scene(3, [-2, -2, 0], [2, 2, 2], [PointCloud(pts, radius=0.05)], name="example_cloud")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(Path(__file__).resolve().parents[1] / "config" / "scenes"))
    out = Path(ap.parse_args().out)
    out.mkdir(parents=True, exist_ok=True)
    scenes = {
        "maze_a": perfect_maze(cells=(10, 10), seed=0),
        "maze_b": braided_maze(cells=(10, 10), seed=1, braid=0.5),
        "maze_c": braided_maze(cells=(8, 8), seed=2, braid=1.0, corridor_px=10, wall_px=2),
        **{f"c3d_{i}": cluttered_3d(seed=i) for i in range(5)},
        "indoor_0": indoor_floorplan(seed=0),
        "indoor_1": indoor_floorplan(seed=1),
        "example_mesh": example_mesh(),
        "example_cloud": example_cloud(),
    }
    for name, sc in scenes.items():
        print(write_scene(sc, out, name))


if __name__ == "__main__":
    main()
