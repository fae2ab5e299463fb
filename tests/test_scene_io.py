"""Scene files: the examples load, save/load round-trips, and bad input gives one clear SceneError."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh

from ntrl_core.scene import (
    Boxes,
    OccupancyImage,
    PointCloud,
    Scene,
    SceneError,
    TriangleMesh,
    load_scene,
    save_scene,
    scene_from_dict,
)

SCENES = Path(__file__).resolve().parents[1] / "config" / "scenes"
EXAMPLES = sorted(SCENES.glob("*.yaml"))


def test_examples_exist():
    names = {p.stem for p in EXAMPLES}
    want = {"maze_a", "maze_b", "maze_c", "indoor_0", "indoor_1", "example_mesh", "example_cloud"}
    assert want | {f"c3d_{i}" for i in range(5)} <= names
    assert sum(p.stat().st_size for p in SCENES.iterdir()) < 1_000_000


@pytest.mark.parametrize("path", EXAMPLES, ids=lambda p: p.stem)
def test_example_loads(path):
    sc = load_scene(path)
    assert sc.name == path.stem and sc.obstacles
    rng = np.random.default_rng(0)
    u = sc.sample_free(200, rng)
    assert np.all(sc.exact_clearance(u) > 0)
    kinds = {"maze": OccupancyImage, "c3d": Boxes, "indoor": Boxes}
    if sc.kind in kinds:
        assert isinstance(sc.obstacles[0], kinds[sc.kind])


def test_example_kinds():
    assert load_scene(SCENES / "maze_a.yaml").kind == "maze"
    assert load_scene(SCENES / "c3d_0.yaml").kind == "c3d"
    assert load_scene(SCENES / "indoor_0.yaml").kind == "indoor"
    assert isinstance(load_scene(SCENES / "example_mesh.yaml").obstacles[0], TriangleMesh)
    assert isinstance(load_scene(SCENES / "example_cloud.yaml").obstacles[0], PointCloud)


def _combined_scene_2d() -> Scene:
    occ = np.zeros((10, 20), dtype=bool)
    occ[2:5, 3:9] = True
    return Scene(
        2,
        [0, 0],
        [4, 2],
        [
            OccupancyImage(occ, [0, 0], [4, 2]),
            Boxes([[3.0, 1.0]], [[0.5, 0.3]], angle=[0.4]),
            PointCloud(np.array([[1.0, 1.5], [1.2, 1.5]]), radius=0.05),
        ],
        kind="generic",
        name="combo",
    )


def test_save_load_roundtrip_2d(tmp_path):
    sc = _combined_scene_2d()
    path = save_scene(sc, tmp_path / "combo.yaml")
    back = load_scene(path)
    assert back.dim == 2 and back.kind == "generic" and len(back.obstacles) == 3
    u = np.random.default_rng(0).uniform(-0.5, 0.5, (2000, 2)) * [1, 0.5]
    np.testing.assert_allclose(back.exact_clearance(u), sc.exact_clearance(u), atol=1e-12)


def test_save_load_roundtrip_3d_mesh_boxes(tmp_path):
    m = trimesh.creation.icosphere(1, radius=0.3)
    q = np.array([[0.1, 0.2, 0.3, 0.9]])
    q /= np.linalg.norm(q)
    box = Boxes([[0.5] * 3], [[0.2, 0.3, 0.4]], quaternion=q)
    obs = [TriangleMesh(m.vertices, m.faces, n_samples=5000), box]
    sc = Scene(3, [-1] * 3, [1] * 3, obs)
    back = load_scene(save_scene(sc, tmp_path / "s3.yaml"))
    u = np.random.default_rng(1).uniform(-0.5, 0.5, (500, 3))
    np.testing.assert_allclose(back.exact_clearance(u), sc.exact_clearance(u), atol=1e-9)


def test_scene_from_dict_relative_paths(tmp_path):
    np.save(tmp_path / "p.npy", np.array([[0.5, 0.5, 0.5]]))
    d = {"dim": 3, "bounds": [[0, 0, 0], [1, 1, 1]], "points": "p.npy", "point_radius": 0.1}
    sc = scene_from_dict(d, tmp_path)
    assert sc.obstacles[0].radius == 0.1


def _write(tmp_path, text: str, name: str = "s.yaml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


H2 = "dim: 2\nbounds: [[0, 0], [1, 1]]\n"
H3 = "dim: 3\nbounds: [[0, 0, 0], [1, 1, 1]]\n"
BAD = [
    ("dim: [2\nbounds: x", "not valid YAML"),
    ("- 1\n- 2\n", "must be a YAML mapping"),
    ("bounds: [[0, 0], [1, 1]]\n", "missing 'dim'"),
    ("dim: 4\nbounds: [[0, 0], [1, 1]]\n", "'dim' must be 2 or 3"),
    ("dim: true\nbounds: [[0, 0], [1, 1]]\n", "'dim' must be 2 or 3"),
    ("dim: 2\n", "missing 'bounds'"),
    ("dim: 2\nbounds: [0, 0, 1, 1]\n", "'bounds' must be [lower corner, upper corner]"),
    ("dim: 2\nbounds: [[0, 0, 0], [1, 1, 1]]\n", "bounds lower corner must be a list of 2"),
    ("dim: 2\nbounds: [[0, a], [1, 1]]\n", "bounds lower corner must be a list of 2 finite numbers"),
    ("dim: 2\nbounds: [[0, 0], [1, .nan]]\n", "bounds upper corner"),
    ("dim: 2\nbounds: [[0, 2], [1, 1]]\n", "upper corner must exceed the lower corner"),
    (H2 + "colour: red\nsize: 3\n", "unknown keys ['colour', 'size']"),
    (H2 + "kind: forest\n", "'kind' must be one of"),
    (H3 + "boxes: [{center: [0, 0], size: [1, 1, 1]}]\n", "boxes[0].center must be a list of 3"),
    (H3 + "boxes: [{center: [0, 0, 0], size: [1, 0, 1]}]\n", "boxes[0].size must be positive"),
    (H3 + "boxes: [{center: [0, 0, 0]}]\n", "boxes[0]: missing 'size'"),
    (
        H3 + "boxes:\n  - {center: [0, 0, 0], size: [1, 1, 1]}\n"
        "  - {center: [0, 0, 0], size: [1, 1, 1], quaternion: [0, 0, 0, 0]}\n",
        "boxes[1].quaternion must be a unit quaternion",
    ),
    (H3 + "boxes: [{center: [0, 0, 0], size: [1, 1, 1], quaternion: [1, 1, 0, 0]}]\n", "unit quaternion"),
    (H3 + "boxes: [{center: [0, 0, 0], size: [1, 1, 1], color: 1}]\n", "boxes[0]: unknown keys ['color']"),
    (H3 + "boxes: {center: [0, 0, 0]}\n", "'boxes' must be a list"),
    (H2 + "boxes: [{center: [0, 0], size: [1, 1], quaternion: [1, 0, 0, 0]}]\n", "rotate about z"),
    (H3 + "image: a.png\n", "'image' obstacles need dim 2"),
    (H2 + "image: missing.png\n", "image file not found"),
    (H2 + "image: garbage.png\n", "cannot read image"),
    (H2 + "image: 3\n", "'image' must be a file path"),
    (H2 + "mesh: room.obj\n", "'mesh' obstacles need dim 3"),
    (H3 + "mesh: missing.obj\n", "mesh file not found"),
    (H3 + "mesh: garbage.obj\n", "garbage.obj"),
    (H3 + "points: pts4.npy\n", "points must be a non-empty (N, 2) or (N, 3)"),
    (H3 + "points: nan.npy\n", "NaN"),
    (H3 + "points: pts2.npy\n", "holds 2D points in a 3D scene"),
    (H3 + "points: cloud.txt\n", "expected .npy or .ply"),
    (H3 + "points: missing.npy\n", "points file not found"),
    (H3 + "points: pts3.npy\npoint_radius: -1\n", "'point_radius' must be"),
    (H3 + "point_radius: 0.1\n", "without 'points'"),
]


@pytest.mark.parametrize("text,msg", BAD, ids=[m for _, m in BAD])
def test_bad_scene_files(tmp_path, text, msg):
    (tmp_path / "garbage.png").write_bytes(b"\x89PNG but not really")
    (tmp_path / "garbage.obj").write_text("hello world\n")
    (tmp_path / "cloud.txt").write_text("1 2 3\n")
    np.save(tmp_path / "pts4.npy", np.zeros((3, 4)))
    np.save(tmp_path / "pts2.npy", np.zeros((3, 2)))
    np.save(tmp_path / "pts3.npy", np.zeros((3, 3)))
    np.save(tmp_path / "nan.npy", np.array([[0, np.nan, 0.0]]))
    p = _write(tmp_path, text)
    with pytest.raises(SceneError) as e:
        load_scene(p)
    assert msg in str(e.value)
    assert str(p) in str(e.value)  # says where


def test_missing_file_and_empty_mesh(tmp_path):
    with pytest.raises(SceneError, match="scene file not found"):
        load_scene(tmp_path / "nope.yaml")
    (tmp_path / "empty.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n")
    p = _write(tmp_path, "dim: 3\nbounds: [[0, 0, 0], [1, 1, 1]]\nmesh: empty.obj\n")
    with pytest.raises(SceneError, match="empty.obj"):
        load_scene(p)
    with pytest.raises(SceneError, match="must be a mapping"):
        scene_from_dict([1, 2])
