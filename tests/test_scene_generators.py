"""Generators: deterministic per seed, connected free space, maze loops, room counts, examples."""
from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from scipy import ndimage

from ntrl_core.scene import (
    Boxes,
    braided_maze,
    cluttered_3d,
    free_space_components,
    indoor_floorplan,
    load_scene,
    perfect_maze,
    write_scene,
)
from ntrl_core.scene.generators import indoor_layout

ROOT = Path(__file__).resolve().parents[1]


def _wall_components(sc) -> int:
    """8-connected obstacle pixel components: 1 iff the free space is simply connected."""
    return ndimage.label(sc.obstacles[0].occupied, structure=np.ones((3, 3)))[1]


def test_perfect_maze_deterministic_connected_tree():
    a, b, c = perfect_maze(seed=3), perfect_maze(seed=3), perfect_maze(seed=4)
    np.testing.assert_array_equal(a.obstacles[0].occupied, b.obstacles[0].occupied)
    assert not np.array_equal(a.obstacles[0].occupied, c.obstacles[0].occupied)
    assert a.kind == "maze" and a.dim == 2
    assert a.maze_graph.cycle_rank() == 0  # a tree: one path class between any two cells
    assert _wall_components(a) == 1
    assert free_space_components(a, cells=102)[0] == 1


@pytest.mark.parametrize("seed,braid", [(1, 0.5), (2, 1.0), (5, 0.3)])
def test_braided_maze_has_loops(seed, braid):
    sc = braided_maze(seed=seed, braid=braid)
    g = sc.maze_graph
    assert g.cycle_rank() >= 1  # more than one homotopy class of paths
    # loops in the cell graph show up in the image: walls that are islands in free space
    assert _wall_components(sc) == 1 + g.cycle_rank()
    assert free_space_components(sc, cells=102)[0] == 1
    assert (g.degree() == 1).sum() < (perfect_maze(seed=seed).maze_graph.degree() == 1).sum()


def test_maze_corridors_reach_full_speed():
    """Corridor half-width exceeds the maze d_max = 0.025 (unit coords) at every cell centre."""
    for sc in (perfect_maze(seed=0), braided_maze(cells=(8, 8), seed=2, braid=1.0, corridor_px=10)):
        occ = sc.obstacles[0].occupied
        w, h = sc.maze_graph.shape
        p = (occ.shape[1] - 2) // w  # corridor + wall pixels
        px = sc.obstacles[0].pixel[0]
        cx = sc.lower[0] + (2 + p * np.arange(w) + (p - 2) / 2) * px
        cy = sc.upper[1] - (2 + p * np.arange(h) + (p - 2) / 2) * px
        pts = np.stack(np.meshgrid(cx, cy), -1).reshape(-1, 2)
        assert sc.exact_clearance(sc.to_unit(pts)).min() > 0.025


def test_cluttered_3d():
    a, b = cluttered_3d(seed=7), cluttered_3d(seed=7)
    np.testing.assert_array_equal(a.obstacles[0].center, b.obstacles[0].center)
    bx = a.obstacles[0]
    assert isinstance(bx, Boxes) and len(bx) == 10 and a.kind == "c3d" and a.dim == 3
    lo, hi = bx.bounds()
    assert np.all(lo >= a.lower) and np.all(hi <= a.upper)
    assert len(np.unique(np.round(bx.size, 6), axis=0)) == 10  # varying sizes
    assert free_space_components(a, cells=40)[0] == 1
    assert not np.array_equal(cluttered_3d(seed=8).obstacles[0].center, bx.center)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_indoor_rooms_and_connectivity(seed):
    sc = indoor_floorplan(seed=seed)
    plan = sc.floor_plan
    assert 7 <= len(plan.rooms) <= 16 and sc.kind == "indoor" and sc.dim == 3
    assert free_space_components(sc, cells=96)[0] == 1
    # closing every door splits the free space into exactly the rooms
    assert free_space_components(plan.scene(2, doors_open=False), cells=160)[0] == len(plan.rooms)
    again = indoor_floorplan(seed=seed)
    np.testing.assert_array_equal(again.obstacles[0].center, sc.obstacles[0].center)


def test_indoor_2d_and_room_count_option():
    sc = indoor_floorplan(seed=4, n_rooms=9, dim=2)
    assert sc.dim == 2 and len(sc.floor_plan.rooms) == 9
    assert free_space_components(sc, cells=160)[0] == 1
    counts = {len(indoor_layout(seed=s).rooms) for s in range(12)}
    assert min(counts) >= 7 and max(counts) <= 16 and len(counts) > 2


def test_write_scene_roundtrip(tmp_path):
    sc = braided_maze(seed=9)
    p = write_scene(sc, tmp_path, "m9")
    assert (tmp_path / "m9.png").is_file()
    back = load_scene(p)
    np.testing.assert_array_equal(back.obstacles[0].occupied, sc.obstacles[0].occupied)
    c = cluttered_3d(seed=1)
    back = load_scene(write_scene(c, tmp_path, "c"))
    np.testing.assert_array_equal(back.obstacles[0].center, c.obstacles[0].center)


def test_make_scenes_reproduces_config(tmp_path, monkeypatch):
    spec = importlib.util.spec_from_file_location("make_scenes", ROOT / "scripts" / "make_scenes.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    monkeypatch.setattr("sys.argv", ["make_scenes.py", "--out", str(tmp_path)])
    mod.main()
    cfg = ROOT / "config" / "scenes"
    for f in sorted(tmp_path.iterdir()):
        ref = cfg / f.name
        assert ref.is_file(), f"{f.name} missing from config/scenes"
        if f.suffix == ".png":
            np.testing.assert_array_equal(np.asarray(Image.open(f)), np.asarray(Image.open(ref)))
        elif f.suffix == ".npy":
            np.testing.assert_array_equal(np.load(f), np.load(ref))
        else:
            assert f.read_text() == ref.read_text(), f.name
